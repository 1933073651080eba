"""services/learner package."""
