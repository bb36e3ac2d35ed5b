"""The paper's controller (Fig. 1): estimator, replanner, target model, compensator and the
model-reaching torque law."""
