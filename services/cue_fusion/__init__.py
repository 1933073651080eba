"""services/cue_fusion package."""
