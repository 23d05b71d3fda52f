"""Failure-detector heads (plain nn.Modules) and the LightningModule that trains them."""
