# Fig. 8 of the paper: continuous y/z tracking on a plane inclined by atan(1/2) about the
# world x axis. Why these numbers: docs/design/contact_world.md (the material) and
# docs/design/runs.md (the geometry).

# The surface's material. make_scenario gives the surface these contact parameters and the
# tool the same friction with no relaxation time of its own.
material:
  stands_for: "medium-soft, resilient rubber: a Shore 30A-class silicone or natural rubber
    sheet (Young's modulus about 1 MPa)"
  hydroelastic_modulus: 1.0e+6     # Pa
  slab_thickness: 0.01             # m, compliant layer over a rigid core
  friction: 0.3                    # the steel tip on it (static = dynamic)
  restitution: 0.7                 # at the approach speed, for the reflected mass (1.49 kg)
  relaxation_time: 0.00258         # s, SAP: the drop returns the restitution
  hunt_crossley_dissipation: 7.17  # s/m, TAMSI: the same restitution

# A ScenarioConfig over its defaults (q0 = panda.Q_HOME, the tool pointing down).
scenario:
  name: incline
  station:
    surface:
      point: [0.306891, 0.0, 0.428682]  # m, 4 cm below the tool point at q0
      normal: [0.0, -0.4472135954999579, 0.8944271909999159]  # (0, -1, 2) / sqrt(5)
  motion:
    # From the tool point at q0 along the normal to 7 mm beyond the plane ("touch"), then
    # 3 cm up the slope, 3 cm below touch and back to it: touch +- 0.03 (0, 2, 1) / sqrt(5).
    waypoints:
    - [0.30689056659294117, -7.583058630289088e-17, 0.4686820523028393]
    - [0.30689056659294117, 0.01913049516849962, 0.43042106196583996]
    - [0.30689056659294117, 0.045963310898497096, 0.4438374698308387]
    - [0.30689056659294117, -0.007702320561497854, 0.4170046541008412]
    - [0.30689056659294117, 0.01913049516849962, 0.43042106196583996]
    v_max: [0.05]                      # m/s
    a_max: [1.0]                       # m/s^2
    dwell: [0.2, 2.0, 1.0, 1.0, 0.0]   # s
  force:
    # The paper's steps at 7 s and 15 s: F_y = -F_z / 2, a push along the normal.
    y:
    - {time: 7.0, value: -2.5}   # s, N
    - {time: 15.0, value: -5.0}
    z:
    - {time: 7.0, value: 5.0}
    - {time: 15.0, value: 10.0}
  duration: 20.0         # s
  operating_force: 10.0  # N, where the probe measures the effective stiffness

# The rest of the run's defaults: the paper's Fig. 8 target model, from K_d = diag(300, 300,
# 300, .5, .5, .5), K_f = 0 to these in contact (Figs. 4-7 switch z only: the defaults).
run:
  target_model:
    Kd_contact: [300.0, 0.0, 0.0, 0.5, 0.5, 0.5]
    Kf_contact: [0.0, -0.5, -0.5, 0.0, 0.0, 0.0]
