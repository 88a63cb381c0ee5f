"""What one LoRA-MM training step costs with the encoders' conv adapters as peft layers and as one merged kernel.

    python -m ppsmm.benchmarks.lora_step --task phone [--method lora-mm|lora] [--batch 64] [--threads 1] [--repeats 5]

`peft-conv` is the layout of ppsmm.lora_mm.v1: peft wraps each encoder `nn.Conv2d` and runs a second, r-channel
convolution beside the frozen one. `merged` is today's (`ppsmm/methods/lora_mm/lora.py`): the kernel is
parametrized as `W + (alpha / r) B A` and runs as one convolution. `frozen-encoders` is `lora-mm.adapt_encoders=false`
(adapters in the transformer layers only, at the rank matched to the same budget over them). Both at the rank LoRA-MM matches to a proxy's
budget, from the same adapter values (B drawn non-zero, copied across by the names `upgrade_peft_conv_names` gives), so the benchmark also
prints how far apart their losses are (the same function: rounding only). Median ms of a whole step (forward,
backward, AdamW) on synthetic observations (each encoder's `fake_input`); the maths is `lora_mm_loss`'s flow matching.
A benchmark, not a test: the numbers depend on the machine.
"""
from __future__ import annotations

import contextlib
import statistics
import time
from typing import Iterator

import torch
from torch import nn

from ppsmm import flow
from ppsmm.benchmarks.train_step import step_arguments
from ppsmm.methods.lora_mm import lora
from ppsmm.registry import TASKS


@contextlib.contextmanager
def peft_convs() -> Iterator[None]:
    """`add_lora` as in ppsmm.lora_mm.v1: the encoders' convolutions wrapped by peft, none parametrized."""
    targets, convs = lora.peft_targets, lora.encoder_convs

    def with_convs(policy: nn.Module, encoders: bool = True) -> list[str]:
        return targets(policy, encoders) + ([n for n, _ in convs(policy)] if encoders else [])

    lora.peft_targets, lora.encoder_convs = with_convs, lambda policy: []
    try:
        yield
    finally:
        lora.peft_targets, lora.encoder_convs = targets, convs


def observations(policy, batch: int, instruction: str) -> tuple[dict[str, torch.Tensor], list[str]]:
    """Synthetic `(batch, *shape)` observations for every encoder the adapted policy reads."""
    encoders = dict(policy.base.obs_encoder.encoders)
    if policy.new_encoder is not None:
        encoders.update(policy.new_encoder.encoders)
    return {k: enc.fake_input(batch, 0) for k, enc in encoders.items()}, [instruction] * batch


def step_loss(policy, obs, text, g: torch.Generator) -> torch.Tensor:
    """The flow-matching loss of one batch (Eq. 6), noise and times drawn from `g`."""
    batch, spec = len(text), policy.action_spec
    a = torch.randn(batch, spec.horizon, spec.dim, generator=g)
    eps, k = torch.randn(a.shape, generator=g), flow.sample_time(batch, g)
    pred = policy.velocity(flow.noise_actions(a, eps, k), k, policy.condition(obs, text))
    return (pred.float() - flow.velocity_target(a, eps)).pow(2).mean()


def time_steps(policy, obs, text, repeats: int) -> float:
    """Median ms of a whole training step after one untimed step."""
    opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-4)
    g, times = torch.Generator().manual_seed(0), []
    for i in range(repeats + 1):
        start = time.perf_counter()
        step_loss(policy, obs, text, g).backward()
        opt.step()
        opt.zero_grad()
        times.append((time.perf_counter() - start) * 1000.0)
    return statistics.median(times[1:])


def main(argv: list[str] | None = None) -> None:
    p = step_arguments(__doc__, "task whose extra sensor LoRA-MM adds", 5)
    p.add_argument("--method", choices=("lora-mm", "lora"), default="lora-mm",
                   help="lora-mm (adapters + the new sensor's encoder) or lora (adapters alone, the base's sensors)")
    p.add_argument("--base", default=None, help="base checkpoint folder (default: the shipped base)")
    args = p.parse_args(argv)
    if args.batch < 1 or args.repeats < 1:
        p.error(f"--batch and --repeats: expected >= 1, got {args.batch} and {args.repeats}")
    torch.set_num_threads(args.threads)
    from ppsmm.bases import make_base
    from ppsmm.methods.lora_mm.method import _Builder, base_path
    from ppsmm.methods.context import DEFAULT_PROXY
    from ppsmm.methods.shared import build_proxy

    cls = TASKS.get(args.task)
    specs, base = dict(cls.specs_for(cls.Config())), make_base(args.base)
    new = {k: s for k, s in specs.items() if k not in base.sensor_specs} if args.method == "lora-mm" else {}
    build = _Builder(base_path(base), new, dict(DEFAULT_PROXY.encoders), DEFAULT_PROXY.token_dim,
                     dict(DEFAULT_PROXY.encoder_kwargs))
    budget = build_proxy(specs, base, DEFAULT_PROXY, "budget").trainable_parameters()
    rank = build.matched_rank(budget)
    torch.manual_seed(0)
    with peft_convs():
        peft = build(rank).train()
    for name, param in peft.named_parameters():
        if "lora_B" in name:
            nn.init.normal_(param, std=0.01)  # B = 0 would make the two layouts agree trivially
    merged = build(rank).train()
    merged.load_state_dict(peft.state_dict())  # the same adapters, under the merged layout's names
    obs, text = observations(merged, args.batch, cls.instruction)
    with torch.no_grad():
        gap = abs(step_loss(merged, obs, text, torch.Generator().manual_seed(1)).item()
                  - step_loss(peft, obs, text, torch.Generator().manual_seed(1)).item())
    rows = {"peft-conv": time_steps(peft, obs, text, args.repeats), "merged": time_steps(merged, obs, text, args.repeats)}
    # `lora-mm.adapt_encoders=false`: adapters in the transformer layers only, at the rank matched over them
    unadapted = _Builder(build.path, build.new_specs, build.encoders, build.width, build.encoder_kwargs, False)
    frozen_rank = unadapted.matched_rank(budget)
    rows[f"frozen-encoders (rank {frozen_rank})"] = time_steps(unadapted(frozen_rank).train(), obs, text, args.repeats)
    print(f"{args.task}: {args.method} rank {rank}, batch {args.batch}, {args.threads} thread(s), median of {args.repeats}")
    for name, ms in rows.items():
        print(f"{name:<28} {ms:>10.1f} ms per step")
    print(f"merged speed-up {rows['peft-conv'] / rows['merged']:.2f}x; loss gap with the same adapters {gap:.2e}")


if __name__ == "__main__":
    main()
