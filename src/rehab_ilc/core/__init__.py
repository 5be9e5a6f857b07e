"""The compiled core every path shares: the plant (:mod:`.plant`: derivative, RK4, sensors,
valves) and the controller's period (:mod:`.cycle`). The simulation's trials and batches, the
real-time loop and the rig server step the same functions, so each law, model and sensor
exists once."""
