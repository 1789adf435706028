# The chapter's experiment (§4.1).  Units: m, s, rad.
# docs/deviations.md §4: v_r and v_t are in m/s (the chapter prints m/s^2).
# The defaults of every task file (mk3s_gym.defaults): a key a task file omits takes its value here,
# except the path, which never defaults.  The arm and servo (links, max_joint_acceleration, servo,
# sample_time: the chapter's §4.1 values) live in robot.yaml only; set here, a key would win over it.
waypoints:                      # start, corner 1, corner 2, end (m)
  - [0.35, 0.0, 0.10]
  - [0.41, 0.1, 0.15]
  - [0.28, -0.1, 0.30]
  - [0.35, 0.0, 0.35]
rated_velocity: 0.15            # v_r (m/s)
corner_velocity: 0.02           # v_t (m/s), one value for every corner
tolerance: 1.0e-3               # rho (m)
poles:                          # compensator poles (1/s)
  mu1: -60.0
  mu2: -60.0
  gamma: -200.0
# Fraction of rho left to the servo's own tracking error: arcs use rho * (1 - margin).
tolerance_margin: 0.2
# Conventional baseline of §4.1: uniform speed along the sharp polyline (m/s).
conventional_velocity: 0.05
# Fractions of the joint acceleration limits and of v_r the planner leaves free for the
# compensated servo's transient (T(s) overshoots; the held taught data adds a ripple).
# auto: derived from the servo's gains, sample time and poles (docs/analytic.md);
# a number in [0, 1): a fixed fraction.
accel_margin: auto
velocity_margin: auto
