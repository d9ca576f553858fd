"""Refinement stage: crop from the initial pose, pose-induced flow, the refine loop."""
