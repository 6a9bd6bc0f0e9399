"""LIBERO (LIBERO-GOAL, LIBERO-10) as a second simulation backend, on robosuite 1.4.

Tasks `libero_goal/<task>` and `libero_10/<task>`; the env (`env.LiberoEnv`) has the twin's
surface with exact snapshots (`physics`), relation maps from the BDDL goal (`goals`), stages
(`task`), scripted skills (`skills`) and the chunked expert / nominal stand-in (`policies`).
Importing this package imports nothing of LIBERO; its modules that drive robosuite need the
`libero` extra (its own venv, since hf-libero pins mujoco < 3.4: `make libero`).
"""
