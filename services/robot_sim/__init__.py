"""services/robot_sim package."""
