"""The learner service: LUNAA (Algorithm 1) as pure indicators, agent, reference loop and
compiled engine, the live session (session.py) and its Zenoh adapter (node.py)."""
