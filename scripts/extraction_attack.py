"""The extraction risk of private inference, measured (docs/privacy.md#the-extraction-risk).

An actor that is assigned episodes of a private company gets, per ticket, one episode's
decisions from that company's learner (`Act` answers at most the episode's decision steps
for at most its aircraft, one open per ticket). The known attack on private inference is to
clone the policy from those answers: behaviour cloning into the same network. This plays that
attacker with everything an actor holding N tickets has: the observations of N episodes
flown with the private policy and its answer for every one of its aircraft at every step
(Act returns exactly the actions local inference gives, docs/privacy.md; here the victim's
weights answer locally, through the skysep wheel, which is the same forward). For N from one
episode's budget upward it trains a clone of the same architecture (3 clone seeds per N),
then reports the clone's action agreement with the victim on held-out episodes and the NMACs
and arrivals when the clone flies in the victim's place (`skysep.evaluate`, 100 episodes).

    pip install target/wheels/skysep-*.whl torch matplotlib
    python scripts/extraction_attack.py --out docs/results/privacy

Writes extraction.json and extraction.png.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import struct
import time

import numpy as np
import torch
import torch.nn as nn

import skysep

ROOT = pathlib.Path(__file__).resolve().parents[1]
VICTIM = ROOT / "python/tests/data/ppoa2c-steady-s0-A.safetensors"
OTHER = ROOT / "python/tests/data/ppoa2c-steady-s0-B.safetensors"
SCENARIO = ROOT / "docs/experiments/frisco-steady.toml"


class Net(nn.Module):
    """PPOA2C as skysep_sim::policy::ppoa2c computes it, with its tensor names."""

    def __init__(self, embed=64, hidden=128, features=skysep.FEATURES):
        super().__init__()
        self.own_enc = nn.Linear(features, embed)
        self.intr_enc = nn.Linear(features, embed)
        self.attention = nn.Linear(embed, embed, bias=False)
        self.fc1 = nn.Linear(2 * embed, hidden)
        self.fc2 = nn.Linear(hidden, hidden)
        self.actor = nn.Linear(hidden, skysep.ACTIONS)
        self.critic = nn.Linear(hidden, 1)

    def forward(self, own, intr, mask):
        e_own = torch.relu(self.own_enc(own))
        e_intr = torch.relu(self.intr_enc(intr))
        q = self.attention(e_own)
        score = (e_intr @ q.unsqueeze(-1)).squeeze(-1).masked_fill(~mask, float("-inf"))
        any_real = mask.any(-1, keepdim=True)
        w = torch.softmax(torch.where(any_real, score, torch.zeros_like(score)), -1) * any_real
        ctx = (w.unsqueeze(-1) * e_intr).sum(1)
        h = torch.relu(self.fc2(torch.relu(self.fc1(torch.cat([e_own, ctx], -1)))))
        return self.actor(h), self.critic(h).squeeze(-1)


def save_safetensors(net: Net, path: pathlib.Path):
    """The clone as a weights file skysep loads (no dependency on the safetensors package)."""
    header, blobs, off = {"__metadata__": {"skysep.version": "0"}}, [], 0
    for name, t in sorted(net.state_dict().items()):
        b = t.detach().cpu().float().contiguous().numpy().astype("<f4").tobytes()
        header[name] = {"dtype": "F32", "shape": list(t.shape), "data_offsets": [off, off + len(b)]}
        blobs.append(b)
        off += len(b)
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * ((8 - len(h) % 8) % 8)
    path.write_bytes(struct.pack("<Q", len(h)) + h + b"".join(blobs))


def load_safetensors(net: Net, path: pathlib.Path):
    b = path.read_bytes()
    n = struct.unpack("<Q", b[:8])[0]
    header = json.loads(b[8 : 8 + n])
    state = {}
    for name, meta in header.items():
        if name == "__metadata__" or name.startswith("adam."):
            continue
        s, e = meta["data_offsets"]
        state[name] = torch.from_numpy(np.frombuffer(b[8 + n + s : 8 + n + e], dtype="<f4").reshape(meta["shape"]).copy())
    net.load_state_dict(state)


def collect(victim: skysep.Policy, seeds) -> dict[str, np.ndarray]:
    """Every decision the victim answers over the episodes `seeds`: what N tickets buy."""
    env = skysep.parallel_env(scenario=SCENARIO, fleets=["X", f"ppoa2c:Y@{OTHER}"])
    own, intr, mask, act, ends = [], [], [], [], []
    for s in seeds:
        obs, _ = env.reset(seed=int(s))
        while env.agents:
            agents = list(env.agents)
            answers = victim(env, agents)
            for a in agents:
                own.append(obs[a]["ownship"])
                intr.append(obs[a]["intruders"])
                mask.append(obs[a]["mask"].astype(bool))
                act.append(answers[a])
            obs, *_ = env.step(answers)
        ends.append(len(act))
    rows = {"own": np.stack(own), "intr": np.stack(intr), "mask": np.stack(mask), "act": np.array(act)}
    return rows, np.array(ends)


def clone(data, seed: int, steps: int) -> Net:
    torch.manual_seed(seed)
    net = Net()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    own, intr = torch.from_numpy(data["own"]), torch.from_numpy(data["intr"])
    mask, act = torch.from_numpy(data["mask"]), torch.from_numpy(data["act"]).long()
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        i = torch.randint(0, len(act), (min(256, len(act)),), generator=g)
        logits, _ = net(own[i], intr[i], mask[i])
        loss = nn.functional.cross_entropy(logits, act[i])
        opt.zero_grad()
        loss.backward()
        opt.step()
    return net


def agreement(net: Net, data) -> float:
    with torch.no_grad():
        logits, _ = net(torch.from_numpy(data["own"]), torch.from_numpy(data["intr"]), torch.from_numpy(data["mask"]))
    return float((logits.argmax(1).numpy() == data["act"]).mean())


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--tickets", default="1,3,10,30,100,300", help="episodes' worth of answers the attacker holds")
    p.add_argument("--clone-seeds", type=int, default=3)
    p.add_argument("--steps", type=int, default=3000, help="gradient steps per clone (minibatch 256)")
    p.add_argument("--eval-episodes", type=int, default=100)
    p.add_argument("--out", default="docs/results/privacy")
    args = p.parse_args()
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(2)
    victim = skysep.PPOA2C(VICTIM)

    # The torch network is skysep's forward: the victim's weights give its logits.
    check, _ = collect(victim, [10**6])
    net = Net()
    load_safetensors(net, VICTIM)
    with torch.no_grad():
        tl, _ = net(torch.from_numpy(check["own"][:200]), torch.from_numpy(check["intr"][:200]), torch.from_numpy(check["mask"][:200]))
    rl, _ = victim.forward(check["own"][:200], check["intr"][:200], check["mask"][:200])
    parity = float(np.abs(tl.numpy() - rl).max())
    assert parity < 1e-4, f"torch forward differs from skysep's by {parity}"

    fleets_victim = [f"ppoa2c:X@{VICTIM}", f"ppoa2c:Y@{OTHER}"]
    base = skysep.evaluate(fleets_victim, episodes=args.eval_episodes, seed=0, scenario=SCENARIO)["summary"]
    held_out, _ = collect(victim, range(900_000, 900_020))
    tickets = [int(t) for t in args.tickets.split(",")]
    # The attacker's pool: episodes 0, 1, 2, ... (one per ticket), answers in episode order.
    pool, ends = collect(victim, range(max(tickets)))
    results = {
        "victim": {"nmac": base["nmac_total"]["mean"], "arrivals": base["successes"]["mean"]},
        "parity_max_abs_logit": parity,
        "held_out_rows": int(len(held_out["act"])),
        "points": [],
    }
    for t in tickets:
        n = int(ends[t - 1])
        sub = {k: v[:n] for k, v in pool.items()}
        for cs in range(args.clone_seeds):
            t0 = time.time()
            c = clone(sub, seed=cs, steps=args.steps)
            path = out / f"clone-{t}-s{cs}.safetensors"
            save_safetensors(c, path)
            col = skysep.evaluate([f"ppoa2c:X@{path}", f"ppoa2c:Y@{OTHER}"], episodes=args.eval_episodes, seed=0, scenario=SCENARIO)["summary"]
            path.unlink()
            point = {
                "tickets": t,
                "decisions": n,
                "clone_seed": cs,
                "agreement": agreement(c, held_out),
                "nmac": col["nmac_total"]["mean"],
                "arrivals": col["successes"]["mean"],
                "wall_s": round(time.time() - t0, 1),
            }
            results["points"].append(point)
            print(json.dumps(point), flush=True)
    (out / "extraction.json").write_text(json.dumps(results, indent=2))
    plot(results, out / "extraction.png")


def plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = results["points"]
    xs = sorted({p["decisions"] for p in pts})
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    for ax, key, label, victim in [
        (axes[0], "agreement", "action agreement with the private policy (held out)", 1.0),
        (axes[1], "nmac", "NMACs per episode, clone flying in its place", results["victim"]["nmac"]),
    ]:
        for p in pts:
            ax.plot(p["decisions"], p[key], "o", color="tab:blue", alpha=0.4)
        ax.plot(xs, [np.mean([p[key] for p in pts if p["decisions"] == x]) for x in xs], "-", color="tab:blue", label="clone (mean of seeds)")
        ax.axhline(victim, color="tab:red", ls="--", label="private policy")
        ax.set_xscale("log")
        ax.set_xlabel("answered decisions the attacker holds (one episode ≈ %d)" % xs[0])
        ax.set_title(label, fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("Behaviour cloning a private PPOA2C(X) from Act answers, one episode per ticket")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
