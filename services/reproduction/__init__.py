"""The paper's gridworld reproduction (Sec. IV-A): the runs, figures and tuning of
``lunaa gridworld``."""
