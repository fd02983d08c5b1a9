"""How well the prompt pool's keys route clouds to their own environment (lifelongpr-plus,
``method.prompt_pool``), on a protocol's data, without training anything.

Each environment's key comes from its training submaps (as a run computes it); the clouds routed
are its evaluation database's (or, on a validation split made by ``lifelongpr validation-split``,
the held-out training runs). Prints one JSON line: the accuracy per environment and its mean.
The routing does not depend on the model, so this is what every pool run of the protocol gets.

    python benchmarks/routing_accuracy.py data/synth-seq2-val/protocol.yaml [--limit 300]
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from lifelongpr.data.benchmark import load_evaluation_sets, load_training_tuples
from lifelongpr.data.clouds import read_submap
from lifelongpr.data.protocol import load_protocol
from lifelongpr.models.cloud_signature import cloud_signature
from lifelongpr.models.prompt_pool import PromptPool


def _clouds(paths: list[str]) -> torch.Tensor:
    return torch.stack([torch.as_tensor(read_submap(p), dtype=torch.float32) for p in paths])


def _signatures(paths: list[str], batch: int = 32) -> torch.Tensor:
    return torch.cat([cloud_signature(_clouds(paths[i:i + batch])) for i in range(0, len(paths), batch)])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("protocol")
    parser.add_argument("--limit", type=int, default=300, help="clouds per environment and set (sampled)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)

    def sample(paths: list[str]) -> list[str]:
        keep = rng.choice(len(paths), min(args.limit, len(paths)), replace=False)
        return [paths[i] for i in sorted(keep)]

    protocol = load_protocol(args.protocol)
    pool = PromptPool(1, num_prompts=1, dim=8)  # routing only: the modules are never run
    routed: dict[str, list[str]] = {}
    for k, env in enumerate(protocol.environments):
        tuples = load_training_tuples(env.train, root=env.root)
        pool.add_entry(env.name, with_prompt=k > 0)
        pool.set_key(env.name, _signatures(sample([t.path for t in tuples])))
        spec = env.evaluation[0]
        sets = load_evaluation_sets(spec.database, spec.query, root=env.root)
        routed[env.name] = sample([p for run in sets.database for p in run.paths])
    accuracy = {}
    for k, name in enumerate(pool.names):
        routes = torch.cat([pool.route(_clouds(routed[name][i:i + 32]))
                            for i in range(0, len(routed[name]), 32)])
        accuracy[name] = round(100.0 * float((routes == k).double().mean()), 1)
    print(json.dumps({"protocol": protocol.name, "routing_accuracy": accuracy,
                      "mean": round(float(np.mean(list(accuracy.values()))), 1),
                      "clouds_per_environment": args.limit}))


if __name__ == "__main__":
    main()
