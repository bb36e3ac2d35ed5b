"""The paper's controller (Fig. 1): estimator, replanner, target model, compensator and the
robust model-reaching torque law, with the task-space helpers they share."""
