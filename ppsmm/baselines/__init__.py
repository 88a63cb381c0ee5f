"""Building blocks of the baselines (DESIGN.md section 1): Residual, LoRA-MM and DSRL.

The methods themselves are in `ppsmm.methods.{residual,lora_mm,dsrl}`; this package holds their networks,
adapters, offline data and training loops, one job per module.
"""
