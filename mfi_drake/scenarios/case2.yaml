# Case II of the paper (Sec. IV, Figs. 4-7): "a stiffer surface", case1's motion and force.
# Why these numbers: docs/design/contact_world.md (the material) and docs/design/runs.md
# (the geometry).

# The surface's material. make_scenario gives the surface these contact parameters and the
# tool the same friction with no relaxation time of its own.
material:
  stands_for: "firm rubber: a Shore 50A-class neoprene or EPDM sheet (Young's modulus about
    2-3 MPa)"
  hydroelastic_modulus: 3.0e+6     # Pa
  slab_thickness: 0.01             # m, compliant layer over a rigid core
  friction: 0.3                    # the steel tip on it (static = dynamic)
  restitution: 0.6                 # at the approach speed, for the reflected mass (3.16 kg)
  relaxation_time: 0.00323         # s, SAP: the drop returns the restitution
  hunt_crossley_dissipation: 6.45  # s/m, TAMSI: the same restitution

# A ScenarioConfig over its defaults (q0 = panda.Q_HOME, the tool pointing down).
scenario:
  name: case2
  station:
    surface:
      point: [0.306891, 0.0, 0.4087]  # m, 6 cm below the tool point at q0
      normal: [0.0, 0.0, 1.0]
  motion:
    # From the tool point at q0 (the model's forward kinematics, every digit) straight down
    # to 7 mm beyond the surface.
    waypoints:
    - [0.30689056659294117, -7.583058630289088e-17, 0.4686820523028393]
    - [0.30689056659294117, -7.583058630289088e-17, 0.4017]
    v_max: [0.1]       # m/s
    a_max: [2.0]       # m/s^2
    dwell: [0.2, 0.0]  # s
  force:
    z:
    - {time: 0.0, value: 10.0, ramp: 0.0}  # s, N, s
  duration: 4.0          # s
  operating_force: 10.0  # N, where the probe measures the effective stiffness
