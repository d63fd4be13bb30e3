"""Language-conditioned action-chunk policies (see policy/model.py)."""
