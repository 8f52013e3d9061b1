# pendctl on the lab PC: the Petric & Situm rig through the PCL-812PG card (/dev/port).
# Install as /etc/pendctl/pendctl.yaml (README: Installing on the lab PC). Measure the
# sensor scalings of YOUR reference cards and put them below, then `pendctl calibrate`.
# Unlike the other variants this file is whole, not `extends: pendulum.yaml`: it is installed
# alone (scripts/install-lab.sh copies it, and only it, to /etc/pendctl/), and the config a real
# rig runs must not change when the simulated rig's file does.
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
  # The simulated rig (the truth `backend.kind: sim` and `pendctl simdaq` simulate). UNUSED on
  # the card: the real rig is its own truth. Every key is optional (config/pendulum.yaml lists
  # them); plant keys left out inherit plant: above.
  seed: 1              # sensor-noise seed of a simulated run; null = fresh each run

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
  calibration_file: /var/lib/pendctl/calibration.yaml  # zeros from `pendctl calibrate` (StateDirectory of the unit)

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
    riccati_floor: 1.0e-12   # process-noise floor, fraction of trace(Qd) on every state [-] (pendulum.yaml)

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
  pd:
    kp: 60.0           # [V/rad]
    kd: 6.0            # [V/(rad/s)]
  gain: null           # explicit K, 5 numbers [V/m, V/(m/s), V/rad, V/(rad/s), V/Pa]; replaces the design
  slider_reference: 0.0  # slider set-point from the stroke centre [m]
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
  kind: pcl812         # sim | pcl812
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
  socket: /run/pendctl/pendctl.sock  # control socket (JSON lines): the unit's RuntimeDirectory
  socket_group: pendctl           # members of this group may use the socket; null = owner only
  exit_on_fault: false            # true: exit non-zero on a trip instead of holding FAULT
  flight_recorder_s: 5.0          # telemetry kept and written on a trip [s]
  flight_recorder_dir: /var/lib/pendctl  # where trip recordings go: the unit's StateDirectory
  status_interval_s: 1.0          # status line and statistics log period [s]
  realtime:
    enabled: true      # try SCHED_FIFO, mlockall, CPU affinity
    required: true     # true: a refusal is an error (exit 2), not a warning: the lab PC must hold the rate
    priority: 80       # SCHED_FIFO priority 1..99
    cpu: null          # pin the loop to this CPU; null = leave it
    lock_memory: true  # mlockall(MCL_CURRENT | MCL_FUTURE)
