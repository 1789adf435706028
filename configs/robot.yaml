# Performer MK-3s arm and servo.  Units: m, s, rad.
# The only source of these defaults: ServoParams(), ArmParams() and every task file that omits
# a key read them here (mk3s_gym.defaults).  Every key is required.
# No public source gives the link lengths; docs/deviations.md §5 fixes these assumed values.
links: [0.10, 0.25, 0.25]                      # L1, L2, L3 (m)
max_joint_acceleration: [0.72, 0.72, 0.72]     # per joint (rad/s^2), chapter §4.1
servo:
  kp: [15.0, 15.0, 15.0]                       # position-loop gain Kp (1/s)
  kv: [15.0, 15.0, 15.0]                       # velocity-loop gain Kv (1/s)
sample_time: 1.0e-3                            # s; the chapter gives none (deviations §5)
