"""Cost of LifelongPR's prompt module beside a MinkLoc3D training step, on the same batch.

    python benchmarks/bench_prompt.py [--batch 32] [--points 4096] [--steps 3] [--threads 2]

One JSON line: median seconds of (a) the prompt module's forward + backward alone, (b) a MinkLoc3D
training step without the prompt (forward, batch-hard triplet loss, backward, Adam step), (c) the
same step with the prompt module feeding MinkLoc3D's input feature, in the prompt phase (backbone
frozen, so its weight gradients are skipped but the backward still runs through it to reach the
prompt) and in the backbone phase. Clouds as ``bench_minkloc3d.py`` makes them (a ground plane and
boxes in [-1, 1]). All timings interleaved in one process, after one warm-up step each.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from bench_minkloc3d import box_clouds, triplet_loss
from lifelongpr.models import create_model
from lifelongpr.models.prompt import PromptModule
from lifelongpr.models.prompted import PromptedModel


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--points", type=int, default=4096)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    clouds = box_clouds(args.batch, args.points, np.random.default_rng(0))

    alone = PromptModule(1)
    torch.nn.init.normal_(alone.mlp_out[-1].weight, std=0.01)

    def prompt_only():
        alone.zero_grad(set_to_none=True)
        alone(clouds).square().mean().backward()

    def model_and_optimizer(prompt: bool, trainable: str):
        model = PromptedModel(create_model("minkloc3d", seed=0))
        if prompt:
            model.add_prompt()
            torch.nn.init.normal_(model.prompt.mlp_out[-1].weight, std=0.01)
        for p in model.backbone.parameters():
            p.requires_grad_(trainable in ("all", "backbone"))
        if prompt:
            for p in model.prompt.parameters():
                p.requires_grad_(trainable == "prompt")
        return model, torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-3)

    def step(model, optimizer):
        optimizer.zero_grad(set_to_none=True)
        triplet_loss(model(clouds, use_prompt=True)).backward()
        optimizer.step()

    plain = model_and_optimizer(False, "all")
    prompt_phase = model_and_optimizer(True, "prompt")
    backbone_phase = model_and_optimizer(True, "backbone")
    configs = {
        "prompt_module_fwd_bwd_s": prompt_only,
        "minkloc3d_step_s": lambda: step(*plain),
        "minkloc3d_prompt_phase_step_s": lambda: step(*prompt_phase),
        "minkloc3d_backbone_phase_step_s": lambda: step(*backbone_phase),
    }
    times = {name: [] for name in configs}
    for i in range(args.steps + 1):
        for name, fn in configs.items():
            t0 = time.perf_counter()
            fn()
            if i > 0:
                times[name].append(time.perf_counter() - t0)
    result = {"bench": "prompt", "batch": args.batch, "points": args.points, "threads": args.threads,
              "steps": args.steps, "prompt_parameters": sum(p.numel() for p in alone.parameters())}
    result.update({name: round(float(np.median(v)), 3) for name, v in times.items()})
    result["prompt_share_of_step"] = round(result["prompt_module_fwd_bwd_s"] / result["minkloc3d_step_s"], 3)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
