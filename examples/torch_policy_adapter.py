"""Worked example: a policy trained outside mpreg, run in mpreg's locked, blinded ledger.

The policy is a plain PyTorch module (an MLP from the state to an action chunk), the kind a lab
has after training with its own code (LeRobot, diffusion_policy, ...). Its checkpoint is a
plain ``torch.save`` of a dict of tensors and numbers; the adapter reads it with
``torch.load(weights_only=True)``, so nothing in the file can execute code. To use your own
policy, copy this file and replace `ChunkMLP` and `make_policy`: mpreg needs only the factory
(``make_policy(checkpoint_path) -> policy``) and the policy's ``reset(seed)`` / ``act(obs)``
(``mpreg.runner.policy_api``).

Train the example on mpreg demonstrations (behavioural cloning, a minute on a CPU), then run the
locked schedule's cell for one setting with it::

    python examples/torch_policy_adapter.py train DEMOS_DIR mlp.pt --iterations 300
    mpreg run --policy examples/torch_policy_adapter.py:make_policy \\
        --checkpoint mlp.pt --setting neither \\
        --demos-sha256 "$(jq -r .dataset_sha256 DEMOS_DIR/meta.json)"
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "example-chunk-mlp/1"
ACTION_DIM = 11


def _module(state_dim: int, hidden: int, chunk: int) -> Any:
    """The network: state -> chunk x 11 actions (normalised units)."""
    import torch

    return torch.nn.Sequential(
        torch.nn.Linear(state_dim, hidden),
        torch.nn.ReLU(),
        torch.nn.Linear(hidden, hidden),
        torch.nn.ReLU(),
        torch.nn.Linear(hidden, chunk * ACTION_DIM),
    )


class ChunkMLP:
    """The policy object mpreg drives: ``reset(seed)``, ``act(obs) -> (chunk, 11)``."""

    obs_mode = "state"

    def __init__(self, net: Any, norm: dict[str, np.ndarray], chunk: int, execute: int) -> None:
        self.net = net.eval()
        self.norm = norm
        self.chunk = chunk
        self.execute = execute

    def reset(self, seed: int) -> None:
        """Nothing random in this policy; a sampling policy would seed its generator here."""
        self.seed = int(seed)

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """The first ``execute`` actions of the predicted chunk (receding horizon)."""
        import torch

        n = self.norm
        s = (np.asarray(obs["state"], dtype=np.float32) - n["state_mean"]) / n["state_std"]
        with torch.no_grad():
            y = self.net(torch.from_numpy(s[None].astype(np.float32)))[0].numpy()
        a = y.reshape(self.chunk, ACTION_DIM) * n["action_std"] + n["action_mean"]
        return a[: self.execute].astype(np.float32)


def make_policy(checkpoint_path: str) -> ChunkMLP:
    """The factory mpreg calls: rebuild the module from a plain state_dict file."""
    import torch

    ck = torch.load(checkpoint_path, map_location="cpu", weights_only=True)
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        raise ValueError(f"not a {FORMAT} checkpoint")
    net = _module(int(ck["state_dim"]), int(ck["hidden"]), int(ck["chunk"]))
    net.load_state_dict(ck["state_dict"], strict=True)
    norm = {k: ck[k].numpy().astype(np.float32) for k in
            ("state_mean", "state_std", "action_mean", "action_std")}  # fmt: skip
    return ChunkMLP(net, norm, int(ck["chunk"]), int(ck["execute"]))


def _episodes(demos_dir: Path) -> list[dict[str, np.ndarray]]:
    """mpreg demonstration episodes (npz of plain arrays; never unpickled)."""
    out = []
    for f in sorted(demos_dir.glob("episode_*.npz")):
        with np.load(f, allow_pickle=False) as z:
            out.append({"state": z["state"], "action": z["action"]})
    if not out:
        raise SystemExit(f"no episode_*.npz in {demos_dir}")
    return out


def train_bc(
    demos_dir: str | Path,
    out: str | Path,
    iterations: int = 300,
    seed: int = 0,
    hidden: int = 128,
    chunk: int = 8,
    execute: int = 4,
) -> Path:
    """Behavioural cloning of state -> next ``chunk`` actions; saves a plain checkpoint."""
    import torch

    torch.manual_seed(seed)
    eps = _episodes(Path(demos_dir))
    xs, ys = [], []
    for ep in eps:
        s, a = ep["state"], ep["action"]
        pad = np.concatenate([a, np.repeat(a[-1:], chunk, axis=0)])
        for t in range(len(a)):
            xs.append(s[t])
            ys.append(pad[t : t + chunk].reshape(-1))
    x, y = np.asarray(xs, np.float32), np.asarray(ys, np.float32)
    acts = y.reshape(-1, ACTION_DIM)
    norm = {
        "state_mean": x.mean(0), "state_std": x.std(0) + 1e-6,
        "action_mean": acts.mean(0), "action_std": acts.std(0) + 1e-6,
    }  # fmt: skip
    xn = (x - norm["state_mean"]) / norm["state_std"]
    yn = ((acts - norm["action_mean"]) / norm["action_std"]).reshape(len(x), -1)
    net = _module(x.shape[1], hidden, chunk)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    xt, yt = torch.from_numpy(xn), torch.from_numpy(yn.astype(np.float32))
    gen = torch.Generator().manual_seed(seed)
    for _ in range(iterations):
        idx = torch.randint(0, len(xt), (min(256, len(xt)),), generator=gen)
        loss = torch.nn.functional.mse_loss(net(xt[idx]), yt[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
    path = Path(out)
    torch.save(
        {
            "format": FORMAT,
            "state_dim": int(x.shape[1]),
            "hidden": hidden,
            "chunk": chunk,
            "execute": execute,
            "state_dict": {k: v.detach().clone() for k, v in net.state_dict().items()},
            **{k: torch.from_numpy(v.astype(np.float32)) for k, v in norm.items()},
        },
        path,
    )
    return path


def main() -> None:
    """``train DEMOS OUT``: fit the example policy on mpreg demonstrations."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    tr = sub.add_parser("train")
    tr.add_argument("demos")
    tr.add_argument("out")
    tr.add_argument("--iterations", type=int, default=300)
    tr.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    path = train_bc(args.demos, args.out, args.iterations, args.seed)
    print(json.dumps({"checkpoint": str(path)}))


if __name__ == "__main__":
    main()
