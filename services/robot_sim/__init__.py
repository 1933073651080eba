"""The robot service (simulated): the gridworld and sorting envs, the simulated teacher, the
pybullet scene and its camera, the live session (session.py) and its Zenoh adapter (node.py)."""
