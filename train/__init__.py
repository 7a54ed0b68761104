"""Training modes and recipes (installed as ``e2e_segpose.train``)."""
