"""A pool of prompt modules, one per environment, each cloud using the one its domain matches.

The faithful LifelongPR trains one prompt module for every domain, so learning a new domain
rewrites the prompt the old ones were using ("the prompt module itself forgets", the paper's own
limit). The pool keeps one :class:`~.prompt.PromptModule` per environment learned after the first
(the first environment trains the plain backbone, so its entry has no module: its prompt is zero,
the backbone alone) and freezes an entry once its stage is over. As L2P does, each entry has a
key, and a cloud uses the entry whose key matches it best:

- the query is :func:`~.cloud_signature.cloud_signature`, parameter-free, so a key computed in its
  own stage keeps matching its domain however the model trains later;
- an entry's key is the mean and variance of its environment's training signatures (computed
  during that environment's stage, from its training data only);
- a cloud goes to the entry of highest diagonal-Gaussian likelihood (a nearest-mean rule scaled
  per dimension), so no environment label is needed at inference;
- in training the strategy passes each cloud's own entry (``routes``): a replayed sample knows the
  environment it was stored from, and the new samples are the stage's.

Each cloud goes through exactly one module, so the pool costs what one prompt module costs. The
entries grow as a run goes on; a state dict of a larger pool grows this one when loaded (resume,
model files), so a model file needs nothing but the module settings to be rebuilt.
"""

from __future__ import annotations

import torch
from torch import nn

from ..errors import LifelongPRError
from .cloud_signature import SIGNATURE_DIM, cloud_signature
from .prompt import PromptModule

# Floor of a key's variance, relative to the mean variance of its dimension over the entries: a
# dimension that one domain holds almost constant must not decide alone.
VARIANCE_FLOOR = 1e-3


def check_entry_name(name: str) -> str:
    """An entry is named after its environment, and a module's name cannot hold a '.'."""
    if not isinstance(name, str) or not name or "." in name:
        raise LifelongPRError(f"prompt pool: entry name {name!r}: expected a non-empty name without "
                              "'.' (each entry is named after its environment: rename it in the protocol)")
    return name


def key_bytes(entries: int) -> int:
    """Bytes of ``entries`` keys (float32 mean and variance of the signature, and a flag): state
    drawn from each environment's training data, which a fair memory budget counts."""
    return int(entries) * (2 * 4 * SIGNATURE_DIM + 1)


class PoolEntry(nn.Module):
    """One environment of the pool: its key (signature mean and variance) and, for every
    environment but the first, its prompt module."""

    def __init__(self, prompt: PromptModule | None) -> None:
        super().__init__()
        self.register_buffer("key_mean", torch.zeros(SIGNATURE_DIM))
        self.register_buffer("key_var", torch.ones(SIGNATURE_DIM))
        self.register_buffer("has_key", torch.zeros((), dtype=torch.bool))
        self.prompt = prompt


class PromptPool(nn.Module):
    """``forward(clouds (B, N, 3), routes=None) -> (B, N, prompt_dim)``; ``routes`` (B,) int64
    picks each cloud's entry (training), else the keys do (inference)."""

    def __init__(self, prompt_dim: int, **module_cfg) -> None:
        super().__init__()
        self.prompt_dim = int(prompt_dim)
        self.module_cfg = dict(module_cfg)
        PromptModule(self.prompt_dim, **self.module_cfg)  # the settings are checked once, here
        self.entries = nn.ModuleDict()
        self.config = {"kind": "pool", **self.module_cfg}

    # ---- building -------------------------------------------------------------------------

    @property
    def names(self) -> list[str]:
        return list(self.entries.keys())

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise LifelongPRError(f"prompt pool: no entry {name!r} (entries: {self.names})") from None

    def add_entry(self, name: str, with_prompt: bool = True) -> PoolEntry:
        """A new entry (with a fresh, zero-output prompt module unless ``with_prompt`` is False)."""
        if name in self.entries:
            raise LifelongPRError(f"prompt pool: entry {name!r} exists already")
        check_entry_name(name)
        device = self._device()
        prompt = PromptModule(self.prompt_dim, **self.module_cfg).to(device) if with_prompt else None
        entry = PoolEntry(prompt).to(device)
        self.entries[name] = entry
        return entry

    def set_key(self, name: str, signatures: torch.Tensor) -> None:
        """The key of entry ``name`` from its environment's (M, SIGNATURE_DIM) training signatures."""
        if signatures.dim() != 2 or signatures.shape[1] != SIGNATURE_DIM or signatures.shape[0] < 2:
            raise LifelongPRError(f"prompt pool: the key of {name!r} needs at least 2 signatures of "
                                  f"dimension {SIGNATURE_DIM}, got shape {tuple(signatures.shape)}")
        entry = self.entries[name] if name in self.entries else None
        if entry is None:
            raise LifelongPRError(f"prompt pool: no entry {name!r} (entries: {self.names})")
        values = signatures.detach().double()
        entry.key_mean.copy_(values.mean(dim=0).float())
        entry.key_var.copy_(values.var(dim=0).float())
        entry.has_key.fill_(True)

    def trainable_parameters(self, name: str | None = None):
        """The parameters a phase that trains the prompt updates: the newest entry's module (older
        entries stay as their stage left them)."""
        names = self.names
        if not names:
            return []
        entry = self.entries[name or names[-1]]
        return [] if entry.prompt is None else list(entry.prompt.parameters())

    def _device(self) -> torch.device:
        for tensor in list(self.parameters()) + list(self.buffers()):
            return tensor.device
        return torch.device("cpu")

    # ---- routing --------------------------------------------------------------------------

    def route(self, clouds: torch.Tensor) -> torch.Tensor:
        """Each cloud's entry (B,) int64: the key of highest likelihood for its signature."""
        keyed = [i for i, entry in enumerate(self.entries.values()) if bool(entry.has_key)]
        if not keyed:
            raise LifelongPRError("prompt pool: no entry has a key yet, so clouds cannot be routed")
        means = torch.stack([self.entries[self.names[i]].key_mean for i in keyed])
        variances = torch.stack([self.entries[self.names[i]].key_var for i in keyed])
        variances = torch.maximum(variances, VARIANCE_FLOOR * variances.mean(dim=0, keepdim=True)
                                  + 1e-12)
        q = cloud_signature(clouds).to(means.device)
        scores = -0.5 * (((q[:, None, :] - means[None]) ** 2) / variances[None]
                         + variances.log()[None]).sum(dim=-1)
        return torch.as_tensor(keyed, device=clouds.device)[scores.argmax(dim=1).to(clouds.device)]

    # ---- forward --------------------------------------------------------------------------

    def forward(self, clouds: torch.Tensor, routes: torch.Tensor | None = None) -> torch.Tensor:
        if not self.entries:
            raise LifelongPRError("prompt pool: it has no entry")
        if routes is None:
            routes = self.route(clouds)
        routes = torch.as_tensor(routes, device=clouds.device).long().reshape(-1)
        if routes.numel() != clouds.shape[0]:
            raise LifelongPRError(f"prompt pool: {routes.numel()} routes for {clouds.shape[0]} clouds")
        if routes.numel() and (int(routes.min()) < 0 or int(routes.max()) >= len(self.entries)):
            raise LifelongPRError(f"prompt pool: routes outside 0 .. {len(self.entries) - 1}")
        out = clouds.new_zeros(clouds.shape[0], clouds.shape[1], self.prompt_dim)
        entries = list(self.entries.values())
        for i in torch.unique(routes).tolist():
            module = entries[i].prompt
            if module is None:
                continue  # the first environment's entry: no prompt, the backbone alone
            rows = torch.nonzero(routes == i).reshape(-1)
            out = out.index_copy(0, rows, module(clouds.index_select(0, rows)).to(out.dtype))
        return out

    # ---- loading a larger pool ------------------------------------------------------------

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys,
                              unexpected_keys, error_msgs):
        # entries the state holds and this pool does not yet (a later stage's): grow first, in the
        # state's order, so that the children's loading finds them
        start = prefix + "entries."
        for key in state_dict:
            if not key.startswith(start):
                continue
            name = key[len(start):].split(".", 1)[0]
            if name not in self.entries:
                with_prompt = any(k.startswith(f"{start}{name}.prompt.") for k in state_dict)
                self.add_entry(name, with_prompt=with_prompt)
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys,
                                      unexpected_keys, error_msgs)
