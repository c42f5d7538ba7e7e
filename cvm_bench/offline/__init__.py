"""The offline regime (paper Tables 6-8): solver datasets (datasets, data), SAC+BC learners (sac), the trainer (train)."""
