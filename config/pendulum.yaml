# pendctl: the Petric & Situm pneumatic inverted pendulum, on the simulated rig.
#
# SI units throughout (m, kg, s, rad, Pa, V, N) unless a key's name says
# otherwise (max_latency_ms, derivative_cutoff_hz). Every key is validated:
# an unknown key, a wrong type or a meaningless value is a one-line error.
# Override any key from the command line: --set controller.rate_hz=500
# Relative paths are relative to this file's folder.

plant:
  # The paper's list of symbols.
  m1: 1.5          # slider (piston + carriage) mass [kg]
  m2: 0.06         # pendulum mass [kg]
  L: 0.18          # pivot to the pendulum's centre of gravity [m] (rod 0.40 m, telescopic)
  J: 0.0           # pendulum inertia about its centre of gravity [kg m^2]; the paper uses 0 (point mass)
  g: 9.81          # gravity [m/s^2]
  b: 65.0          # viscous friction of the slider [N s/m]
  A: 1.8e-4        # piston area [m^2] (15 mm bore)
  tau: 0.12        # valve + chamber pressure lag, tau dp' + dp = K u [s]
  K: 1.1e5         # pressure gain [Pa/V] (0.11 MPa/V)
  stroke: 0.5      # cylinder stroke, end cap to end cap [m]
  friction:
    # Stick friction of the slider, reset-integrator model (Haessig & Friedland 1991),
    # as the paper simulated it. The paper gives no numbers; these are ASSUMPTIONS:
    # a 15 mm bore cylinder breaks away at about 32-36 N at its minimum operating
    # pressure (catalogue, an upper bound); the running Coulomb force of a good
    # rodless cylinder carriage is a few newtons. `python benchmarks/bench_sim.py`
    # tabulates the effect of 0-10 N (README: the friction table).
    model: reset_integrator   # reset_integrator | none
    coulomb: 3.0              # sliding friction Fc = k z0 [N]
    static: 4.5               # breakaway friction Fs = (1 + a) k z0 [N] (>= coulomb)
    stiffness: 1.0e5          # bristle stiffness k [N/m]: stuck mode sqrt(k/m) = 253 rad/s
    damping: null             # bristle damping beta [N s/m]; null = critical, 2 sqrt(k (m1 + m2))

rig:
  # The simulated rig: the TRUTH the controller meets (backend.kind: sim, and `pendctl simdaq`).
  # plant: above is only the DESIGN model (design, the LQR gain, the Kalman filter); nothing
  # here changes the controller, so `--set rig.K=1.4e5` is a model-mismatch study, not a
  # redesign. Plant keys null: plant:'s value. friction: null = plant.friction; keys given
  # here replace plant.friction's one by one (the others stay plant.friction's).
  m1: null             # slider mass [kg]
  m2: null             # pendulum mass [kg]
  L: null              # pivot to the pendulum's centre of gravity [m]
  J: null              # pendulum inertia about its centre of gravity [kg m^2]
  g: null              # gravity [m/s^2]
  b: null              # viscous friction of the slider [N s/m]
  A: null              # piston area of the first-order drive (F = dp A) [m^2]
  tau: null            # pressure lag of the first-order drive [s]
  K: null              # pressure gain of the first-order drive [Pa/V]
  stroke: null         # cylinder stroke, end cap to end cap [m]
  friction: null       # stick friction of the slider; null = plant.friction
  drive: first_order   # first_order: the paper's (1) with tau, K, A above | pneumatic: two air
                       # chambers through the valve's orifices (pneumatic: below), fitted to (1)
  supply_pressure: 6.0e5        # supply, gauge [Pa]: 6 bar (the paper); the pneumatic drive's
  chamber_mean_pressure: 3.0e5  # (pA + pB) / 2 the first-order drive's transducers read, gauge [Pa]
  delay_s: 0.0         # I/O + computation: a command written at t reaches the valve at t + delay_s [s]
  spool_cutoff_hz: null  # valve spool cut-off [Hz]. first_order: a lag ahead of (1), null = ideal
                         # (the paper's identified (1) holds the valve); pneumatic: null = 95 Hz
                         # (MPYE-5-1/8 catalogue, at full stroke)
  angle_stop: 0.45     # the pendulum falls onto a stop at this |angle| and lies there [rad]
                       # (ASSUMPTION: past limits.angle, inside the angle pot's +-0.495 rad); null = none
  seed: 1              # sensor-noise seed; null = fresh each run
  initial_angle: 0.0   # [rad]
  initial_slider: 0.0  # from the stroke centre [m]
  max_step_s: 1.0e-3   # longest integration sub-step [s]
  sensors:
    # The rig's own sensors: volts = value / scale + offset + noise, then the A/D. scale and
    # offset null: the controller's (sensors: below); set them to simulate a wrong reference
    # card or an unzeroed pot (`pendctl calibrate` then finds the offset). noise: 1 sigma [V].
    slider: {scale: null, offset: null, noise: 1.0e-3}
    angle: {scale: null, offset: null, noise: 1.0e-3}
    pressure_a: {scale: null, offset: null, noise: 2.0e-3}
    pressure_b: {scale: null, offset: null, noise: 2.0e-3}
  pneumatic:
    # drive: pneumatic only (pendctl/model/pneumatic.py). null = the model's value, given here
    # with its source; pressures absolute, sonic conductance 1 l/(s bar) = 1e-8 m^3/(s Pa).
    atmosphere: null         # 101325 Pa: exhaust and ambient (ASSUMPTION: sea level)
    temperature: null        # 293.15 K: supply and chamber air (ASSUMPTION: 20 C, no heating)
    sonic_conductance: null  # 3.1e-8 m^3/(s Pa) per edge at full stroke (ESTIMATE: the MPYE-5-1/4's
                             # catalogue 6.25 l/(s bar) scaled by nominal flow, 700 of 1400 l/min)
    critical_ratio: null     # 0.23: ISO 6358 b (catalogue, MPYE-5-1/4)
    laminar_ratio: null      # 0.995: ISO 6358's laminar region above it (0.995-0.999)
    null_leakage: null       # 4.17e-4 m^3/s = 25 l/min ANR with the spool centred (catalogue maximum):
                             # all four edges leak alike, at the null and closing (ASSUMPTION)
    # Each metering edge's opening against the command from the 5 V null, [volts, share of the
    # nominal flow], piecewise linear (CATALOGUE: FESTO MPYE-5, 2006/03, p. 1.5-5, flow at
    # 6 -> 5 bar against setpoint voltage, read off its graph: 2.7 %/V to 0.2 V, 7 %/V to
    # 0.35 V, 16 %/V to 0.5 V, 31 %/V to 1.33 V, 18-20 %/V to full stroke). From [0, 0] to
    # [5, 1], volts rising, share never falling; null = this table. The leak is apart from it
    flow_curve: [[0.0, 0.0], [0.2, 0.0054], [0.35, 0.0159], [0.5, 0.0399], [1.33, 0.2972],
                 [3.0, 0.64], [5.0, 1.0]]
    flow_scale: null         # 0.733: the curve's scale on this rig (CALIBRATED: the small-signal fit
                             # about the null gives the paper's K = 1.1e5 Pa/V; unpublished, it
                             # lumps the valve's tolerance, the graph reading and the lines)
    spool_damping: null      # 0.7: second-order spool damping ratio (ASSUMPTION)
    spool_order: null        # 2: second-order spool at the cut-off; 1: a first-order lag
    piston_area: null        # 176.7e-6 m^2: SMC CY1S15 catalogue (the paper rounds to 1.8e-4)
    dead_volume_a: null      # 50.5e-6 m^3: end cap, fittings, port, ~1.5 m of 6 mm tube (CALIBRATED
    dead_volume_b: null      # 50.5e-6 m^3   so the small-signal fit gives the paper's tau = 0.12 s)
    polytropic_in: null      # 1.4: a chamber's inflow, charging (Richer & Hurmuzlu 2000); the
    polytropic_out: null     # 1.0: outflow, discharging; both edges flowing, the net flow takes
                             # the flows' weighted mix, so a steady chamber keeps its mass
    polytropic_work: null    # 1.2: on the piston work, Richer & Hurmuzlu (2000)

valve:
  # FESTO MPYE-5 proportional 5/3 valve. 5 V is the spool's mid (closed) position;
  # 0 V is FULL FLOW one way, never a safe output. The null is written on open,
  # every stop, every fault and every exit.
  null_voltage: 5.0   # command with no flow [V]
  min_voltage: 0.0    # lowest command sent [V]
  max_voltage: 10.0   # highest command sent [V]
  dac_bits: 12        # PCL-812PG D/A resolution [bits]
  dac_min: 0.0        # D/A output at code 0 [V]
  dac_max: 10.0       # D/A output at code 4095 [V] (0-10 V reference jumper)

sensors:
  # Volts at the A/D to SI: value = scale * (volts - offset). A reading outside
  # [valid_min, valid_max] is a broken wire or a dead sensor: a fault, never a value.
  # The scalings are ASSUMPTIONS for the simulated rig (the paper gives none):
  # measure your reference cards and put the real numbers here, then run
  # `pendctl calibrate` for the zeros.
  slider:             # FESTO MLO-POT-500 linear potentiometer via its reference card
    channel: 0        # A/D channel 0..15
    scale: 0.05       # [m/V]: +-5 V spans +-0.25 m, the whole stroke
    offset: 0.0       # [V] at the stroke centre
    valid_min: -4.95  # [V]
    valid_max: 4.95   # [V]
  angle:              # Spectrol servo potentiometer via its reference card
    channel: 1
    scale: 0.1        # [rad/V]: +-5 V spans +-0.5 rad (+-28.6 deg)
    offset: 0.0       # [V] with the pendulum upright
    valid_min: -4.95
    valid_max: 4.95
  pressure_a:         # SMC ISE4-01-26 on chamber A: 1-5 V for 0-1 MPa gauge (assumed)
    channel: 2
    scale: 2.5e5      # [Pa/V]
    offset: 1.0       # [V] at 0 Pa gauge
    valid_min: 0.8    # [V] below the live zero: wire broken
    valid_max: 4.95   # [V]
  pressure_b:         # the same on chamber B; dp = pA - pB
    channel: 3
    scale: 2.5e5
    offset: 1.0
    valid_min: 0.8
    valid_max: 4.95
  adc_bits: 12        # A/D resolution [bits]
  adc_range: 5.0      # bipolar full scale, +-5 V jumper [V]
  calibration_file: null   # zeros from `pendctl calibrate`; null = use the offsets above

estimator:
  # Full state from the three measurements [q1, q2, dp].
  kind: kalman               # kalman | filtered_derivative (see README: friction table)
  derivative_cutoff_hz: 20.0 # corner of the filtered derivative s / (s / (2 pi fc) + 1) [Hz]
  lowpass_hz: null           # optional first-order low-pass on q1, q2, dp [Hz]; null = off
  kalman:                    # steady-state Kalman filter on the same ZOH model (kind: kalman)
    # Weights, not measured noise: tuned with controller.lqr for the loop's margins
    # (`pendctl design`) and the stick-friction settle (README "Stability margins").
    force_noise: 1.6         # process noise: unmodelled force on the slider, 1 sigma [N]
    torque_noise: 0.015      # process noise: disturbance torque on the pendulum [N m]
    pressure_noise: 2.3e3    # process noise on dp [Pa]
    slider_noise: 1.2e-4     # measurement noise of q1 [m]
    angle_noise: 5.5e-4      # measurement noise of q2 [rad]
    dp_noise: 1.2e3          # measurement noise of dp [Pa]
    riccati_floor: 1.0e-12   # process-noise floor: this fraction of trace(Qd) on every state's
                             # diagonal of Qd [-], [0, 1e-6]. The noises above leave the slider and
                             # the angle none of their own (Qd rank 3), and scipy's Riccati solver
                             # then fails on some weights (0: none; preflight says so in one line).
                             # A TUNING: trace(Qd) is dp's Pa^2, so 1e-12 is 1.84e-6 on every state,
                             # a 1.4 mm / 1.4 mrad walk per period on the slider and the angle.
                             # 1e-12: PM 56.4 deg at 6.64 Hz, delay margin 23.6 ms; 0: 56.4 deg at
                             # 6.18 Hz, 25.4 ms (`pendctl design --set estimator.kalman.riccati_floor=0`)

controller:
  rate_hz: 200.0       # control loop rate [Hz]
  kind: lqr            # lqr | pd (the paper's first try: PD on the angle only; the slider drifts)
  lqr:
    # The paper started from Q = C'C, R = I. With dp in pascals that weighting is
    # meaningless (a pascal is not a metre), so Q comes from Bryson's rule instead:
    # Q_ii = 1 / (acceptable max of state i)^2, R = 1 / (acceptable valve excursion)^2.
    # Tuned with the Kalman filter in the loop: phase margin 56 deg, delay margin 24 ms at
    # the valve (was 45 deg, 13 ms with [0.05, 0.5, 0.01, 0.5, 2e5] and 2 V).
    state_max: [0.08, 0.4, 0.016, 1.2, 1.6e5]  # [m, m/s, rad, rad/s, Pa]
    input_max: 1.1     # [V] from the null
    Q: null            # explicit Q (5 diagonal values or 5x5); overrides state_max
    R: null            # explicit R [1/V^2]; overrides input_max
    # Design to a specification: `pendctl design` tunes state_max (slider, slider rate, angle,
    # angle rate; dp's stays) and input_max to these targets with scipy's Nelder-Mead from the
    # weights above (pendctl/design/spec.py), prints the tuned weights, each target met or not
    # (one line for a target it cannot meet, with the best value reached) and the fragment to
    # keep them (`--write FILE`). The controller runs the weights above until you keep them.
    # null (the default): no targets, nothing tuned. Needs kind lqr, gain, Q and R null. E.g.
    #   targets: {phase_margin_min_deg: 50, delay_margin_min_s: 0.02, calm_max_s: 1.2}
    # Every key null: not a target. Margins of the loop as run (Kalman filter in it) at the valve:
    #   phase_margin_min_deg  [deg] phase margin at least, (0, 90)
    #   delay_margin_min_s    [s] delay margin at least, (0, 0.25]
    #   peak_sensitivity_max  Ms = 1/min|1+L| at most, (1, 10] (Ms 2: modulus margin 0.5)
    #   crossover_min_hz      [Hz] gain crossover at least, (0, 1000], below rate_hz/2
    #   crossover_max_hz      [Hz] gain crossover at most, (0, 1000], below rate_hz/2, >= min
    # Simulated: 12 s on the lock-step rig made of the design model (plant: as the rig,
    # first-order drive, no delay), the flick at 2 s (as `simulate --duration 12 --flick 2:0.5`):
    #   calm_max_s            [s] |angle| below 0.5 deg to the end at most this long after it, (0, 10]
    #   valve_std_max_v       [V] the valve command's std in the calm after it at most, (0, 5]
    #   flick                 [rad/s] the flick, (0, 5]; default 0.5
    #   evaluations           designs the search may try, [1, 1000]; default 80 (one simulation
    #                         each, ~0.4 s, when a simulated target is set)
    targets: null      # closed-loop targets (above); null = none, the weights as given
  pd:
    kp: 60.0           # [V/rad]
    kd: 6.0            # [V/(rad/s)]
  gain: null           # explicit K, 5 numbers [V/m, V/(m/s), V/rad, V/(rad/s), V/Pa]; replaces the design
  slider_reference: 0.0  # slider set-point from the stroke centre [m]
  output_limit: null   # a fixed bound on the feedback's command from the null [V]; null = none. The
                       # governor below bounds it only while the command oscillates: a fixed bound small
                       # enough for the pneumatic rig's delay leaves too little for a flick on the
                       # first-order one (docs/robust-default.md)
  friction_compensation:
    # Added to the feedback's command while RUNNING only (never outside it), at most limit_share
    # of the valve span either way. README "Friction compensation" tabulates every kind
    # on 0-10 N of Coulomb friction. None meets issue 11's goal past 2 N. stick cuts plain LQR's
    # stick-slip cycle from 0.37 to about 0.2 deg, under the 0.25 deg "calm" of the shipped
    # controller's goal (docs/robust-default.md), for a slightly louder valve: the default since then.
    kind: stick          # none | coulomb | dither | knocker | stick
    limit_share: 0.1     # bound on the compensator's output, share of valve max - min (0.1: +-1 V)
    coulomb:             # kind coulomb: force tanh(v / velocity_band) in the sign of the slider velocity
      force: 3.0         # Coulomb force fed forward [N] (plant.friction.coulomb)
      velocity_band: 0.01  # smoothing of the sign [m/s]
    dither:              # kind dither: a periodic signal on the valve command
      amplitude: 0.5     # [V] (at most limit_share x the valve span)
      frequency_hz: 20.0 # [Hz], below half controller.rate_hz; the loop crosses over at ~7 Hz
      waveform: sine     # sine | square
    knocker:             # kind knocker (Hagglund 2002): pulses in the direction the command moved
      amplitude: 1.0     # pulse height [V] (at most limit_share x the valve span)
      width_s: 0.005     # pulse length [s], at least one control period
      interval_s: 0.025  # pulse to pulse [s], longer than width_s
    stick:               # kind stick: the angle gains raised while the slider is stuck, a pull-back at breakaway
      band: 3.0e-4       # the slider estimate inside +-band [m] ...
      hold_s: 0.05       # ... for this long [s] with the piston force past force_gate: stuck
      force_gate: 0.5    # [N]: a still slider with less force on it is balanced, not stuck
      boost: 1.0         # while stuck the angle and angle-rate gains are (1 + boost) x the LQR's
      rate_cutoff_hz: 8.0  # the extra rate term's low-pass [Hz], below half controller.rate_hz
      deadband: 0.0      # on the extra demand, in angle [rad]
      kick_gain: 0.2     # at breakaway, the force pulled back at this gain [V/N] ...
      kick_ratio: 0.6    # ... toward this share of the breakaway force ...
      kick_s: 0.03       # ... for this long [s]
      output_cutoff_hz: 20.0  # the kind's output low-pass [Hz] (0: none), below half controller.rate_hz

  governor:
    # The chatter governor (pendctl/control/governor.py, docs/robust-default.md): the feedback's
    # bound contracts while the valve command oscillates above highpass_hz, and widens when quiet.
    # The loop tolerates a drive gain g x the design's for ~24 ms / g of I/O delay; a real
    # proportional valve past its fine-metering zone has 5-10x the null's gain, so a few ms of
    # delay make a large command a limit cycle. Off, or never contracted: the ungoverned command.
    enabled: true
    highpass_hz: 4.0     # separates oscillation (6-20 Hz) from balancing (a flick's recovery: 1-3 Hz) [Hz]
    rms_hz: 1.5          # corner of the high-passed command's mean square [Hz]
    threshold: 0.5       # RMS of the high-passed command that contracts the bound [V] (calm: ~0.2 V)
    floor: 1.0           # the narrowest bound [V from the null]: what holds the pendulum with delay
    contract_rate: 6.0   # while oscillating the bound falls as exp(-contract_rate t) [1/s]
    recover_rate: 0.3    # while quiet it widens at this rate [V/s], to no bound past its ceiling
    min_reversals: 4     # an oscillation, not a flick's one slam: the high-passed command swings past
    reversal_window_s: 0.3  # +-threshold this many times within this window [s] before it contracts

limits:
  stroke: 0.2          # trip when the slider is farther than this from the centre [m] (< stroke/2)
  angle: 0.35          # trip when |angle| exceeds this [rad] (20 deg)
  pressure_min: -1.0e5 # trip when a chamber reads below this, gauge [Pa]
  pressure_max: 8.0e5  # trip when a chamber reads above this, gauge [Pa]
  max_latency_ms: 25.0 # trip when a cycle starts later than this behind schedule [ms]
  max_corrupt_frames: 3  # corrupt bridge frames in a row before a trip
  arm_angle: 0.03      # capture window: |angle| below this [rad] ...
  arm_stroke: 0.05     # ... and |slider| within this of the reference [m] ...
  arm_hold_s: 0.5      # ... for this long [s] before the controller takes over

backend:
  kind: sim            # sim | pcl812
  sim:
    mode: realtime     # realtime (wall clock) | lockstep (one period per read); the rig is rig:
  pcl812:
    base_address: 0x220  # I/O base of the card
    transport: devport   # devport (/dev/port, needs CAP_SYS_RAWIO) | serial (a bridge)
    device: /dev/port
    baudrate: 921600     # serial transport only: the bridge's UART rate, 8N1
    check_baud: auto     # refuse a baudrate too slow for a cycle in half the period: true | false |
                         # auto (true unless the device is a pty or USB CDC-ACM, which ignore baud)
    link_timeout_s: 0.02 # reply deadline for one bridge round trip [s]
    adc_gain_code: 0     # 0..4: full scale / 2**code
    dac_channel: 1       # D/A channel wired to the valve (1 or 2)
    drdy_poll_max: 200   # DRDY polls before a conversion timeout
    settle_us: 2.0       # multiplexer settle after a channel change [us]

daemon:
  socket: /tmp/pendctl-sim.sock   # control socket (JSON lines); the lab unit uses /run/pendctl/
  socket_group: null              # group allowed on the socket; null = owner only
  exit_on_fault: false            # true: exit non-zero on a trip instead of holding FAULT
  flight_recorder_s: 5.0          # telemetry kept and written on a trip [s]
  flight_recorder_dir: /tmp/pendctl-sim  # where trip recordings go
  status_interval_s: 1.0          # status line and statistics log period [s]
  realtime:
    enabled: true      # try SCHED_FIFO, mlockall, CPU affinity
    required: false    # true: a refusal is an error (exit 2), not a warning
    priority: 80       # SCHED_FIFO priority 1..99
    cpu: null          # pin the loop to this CPU; null = leave it
    lock_memory: true  # mlockall(MCL_CURRENT | MCL_FUTURE)
