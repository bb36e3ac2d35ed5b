# Case I's motion and force on the Kelvin-Voigt plate (mfi_drake.station.kelvin_voigt): an
# environment whose eq. (8) truth is exact. Why these numbers: docs/design/contact_world.md.

# The plate's top layer. Its dissipation and friction are the pair's before materials were
# stated, which keeps the spring-damper's law; no restitution is stated (the drop's is the
# spring-damper's).
material:
  stands_for: "the Kelvin-Voigt plate's stiff top layer (its modulus is the plate's
    contact_modulus); the environment is the spring and damper"
  hydroelastic_modulus: 1.0e+5    # Pa
  slab_thickness: 0.01            # m
  friction: 0.3
  restitution: null
  relaxation_time: 0.2            # s, SAP
  hunt_crossley_dissipation: 5.0  # s/m, TAMSI

# A ScenarioConfig over its defaults (q0 = panda.Q_HOME, the tool pointing down).
scenario:
  name: kelvin_voigt
  station:
    surface:
      point: [0.306891, 0.0, 0.4087]  # m, 6 cm below the tool point at q0
      normal: [0.0, 0.0, 1.0]
    plate:
      enabled: true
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
