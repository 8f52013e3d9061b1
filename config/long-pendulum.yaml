# pendctl: the Petric & Situm pendulum with its telescopic rod pulled out to about double
# length (the paper's Fig. 5), on the simulated rig. Everything else is config/pendulum.yaml's
# (extends: below; this file's keys are laid over it, and --set over both); the LQR gain is
# redesigned on this L = 0.36 m model from the same Bryson maxima
# (`pendctl design --config config/long-pendulum.yaml` shows it).

extends: pendulum.yaml

plant:
  L: 0.36          # DOUBLED pendulum: pivot to centre of gravity [m] (the paper's Fig. 5)
