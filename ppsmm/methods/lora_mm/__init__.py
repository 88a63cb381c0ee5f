"""The LoRA-MM baseline and plain LoRA fine-tuning of the base: the methods (`method`), the adapted policy and its
loss (`policy`), and the adapters themselves (`lora`)."""
from ppsmm.methods.lora_mm.method import LoRAMM, LoRATuned  # noqa: F401  (registration)
