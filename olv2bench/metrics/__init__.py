"""The metrics: distances, matching, per-frame evidence, DET, TOP and OLS."""
