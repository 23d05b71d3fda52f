"""Stage 2: train the action-conditioned predictor (ACPredictorModule, RolloutDataModule, token cache)."""
