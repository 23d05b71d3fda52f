"""The Lightning verbs (fit / validate / test / predict) through one LightningCLI subclass."""
