"""Execution modes and the one tick step they share (twin episodes, collection, evaluation and the
deploy loop): observation -> nominal chunk -> native FRR action -> evidence -> governor -> safety.

- `observation.RobotObs`: what the robot knows at a tick (joints, FK, its perception).
- `modes.MODES`: the execution modes by name (base, frequent, frr, frr_mod, cerevla, expert, ...).
- `sources`: nominal chunk and residual sources (the twin's scripted ones; others by entry point).
- `safety.SafetyLayer`: joint limits and the maximum step per tick, applied to every command.
- `tick.TickStep`: one control tick of any mode, the only place the decision is made.
"""
