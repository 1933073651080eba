"""The launchers: ``lunaa service``, ``lunaa router`` and ``lunaa up`` (cli.py), the children
they start and the checks before start (children.py), and the supervisor that restarts them."""
