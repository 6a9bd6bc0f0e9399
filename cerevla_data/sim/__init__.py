"""The simulators: the SO-101 twin (scene from MjSpec, physics with exact snapshots, tasks, cameras), LIBERO
behind the same surface (`backends.make_env`), the privileged scripted policies and the gym wrapper."""
