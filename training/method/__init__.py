"""The method: plan search, the sequence data, the models and the trainer (DT and DT-Pro)."""
