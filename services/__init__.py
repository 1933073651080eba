"""LUNAA's code: the services on the bus (learner, robot_sim, cue_fusion, study_server), the
contract layer below them (common, protocols, studies, timing), the offline jobs behind the
``lunaa`` command (reproduction, replay, analysis, simulate, play, export) and the launchers
(cli.py, launch/). docs/ARCHITECTURE.md maps every module."""
