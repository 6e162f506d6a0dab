"""Training and evaluation data: synthetic videos, the SurgAtt layout, array datasets."""
