"""The physical model: pure functions of pytrees.

- :mod:`.params` -- the vehicle's and the load's parameters (Table 1, motor and drag constants);
- :mod:`.rotors` -- the rotor model, the clip and attitude-priority mixers, the motor law;
- :mod:`.plant` -- the state, the coupled vector field of vehicle and taut cable, the status bits;
- :mod:`.cable`, :mod:`.cable_events` -- the hybrid taut/slack and the elastic cable and the ground, their
  fixed step with the switches located inside it;
- :mod:`.wind`, :mod:`.environment`, :mod:`.sensing` -- wind and turbulence, the environment a run flies
  in, the noisy and late measurement.
"""
