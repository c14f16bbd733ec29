"""bpda-slam core: the pure, headless BPDA-GMM estimator (DESIGN.md §1-§5)."""
