"""CleanRL-style PPO for one company on skysep's vectorised environment.

Company A (configuration X) learns a shared per-aircraft policy while company B flies the
rule-based baseline inside the simulator; every aircraft of A is one row of the batch at each
decision. One file, top to bottom: rollout, GAE per aircraft slot, clipped PPO update.

    pip install target/wheels/skysep-*.whl torch     # the wheel ./test.sh builds (docs/python.md)
    python examples/ppo_fleet.py --out runs/ppo-fleet      # 1,500 episodes, ~90 s on 2 cores

Writes ``curve.csv`` (per finished episode: A's return, arrivals, NMAC losses) and, if
matplotlib is installed, ``curve.png``. docs/python.md#example shows a run.
"""

from __future__ import annotations

import argparse
import csv
import os
import time

import numpy as np
import torch
import torch.nn as nn

import skysep


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=1500, help="train until this many episodes have finished")
    p.add_argument("--num-envs", type=int, default=16)
    p.add_argument("--num-steps", type=int, default=128, help="decision steps per rollout")
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--gae-lambda", type=float, default=0.95)
    p.add_argument("--update-epochs", type=int, default=4)
    p.add_argument("--minibatches", type=int, default=4)
    p.add_argument("--clip-coef", type=float, default=0.2)
    p.add_argument("--ent-coef", type=float, default=0.01)
    p.add_argument("--vf-coef", type=float, default=0.5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scenario", default=None, help="scenario TOML (default: the built-in Frisco)")
    p.add_argument("--out", default="runs/ppo-fleet")
    return p.parse_args()


class Agent(nn.Module):
    """Ownship encoder, masked attention over intruder encodings, actor and critic heads."""

    def __init__(self, features: int, embed: int = 32, hidden: int = 64):
        super().__init__()
        self.own = nn.Linear(features, embed)
        self.intr = nn.Linear(features, embed)
        self.body = nn.Sequential(nn.Linear(2 * embed, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh())
        self.actor = nn.Linear(hidden, skysep.ACTIONS)
        self.critic = nn.Linear(hidden, 1)

    def forward(self, own, intr, mask):
        q = torch.tanh(self.own(own))  # [B, E]
        k = torch.tanh(self.intr(intr))  # [B, K, E]
        score = (k @ q.unsqueeze(-1)).squeeze(-1).masked_fill(~mask, -1e9)  # [B, K]
        w = torch.softmax(score, dim=-1) * mask.any(-1, keepdim=True)
        ctx = (w.unsqueeze(-1) * k).sum(1)
        h = self.body(torch.cat([q, ctx], dim=-1))
        return self.actor(h), self.critic(h).squeeze(-1)


def main():
    args = parse_args()
    os.makedirs(args.out, exist_ok=True)
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    venv = skysep.VectorEnv(args.num_envs, scenario=args.scenario, fleets=["X", "rule-based:Y"], seed=args.seed)
    E, N = venv.num_envs, venv.num_aircraft
    K, F = venv.scenario.max_intruders, skysep.FEATURES
    agent = Agent(F)
    opt = torch.optim.Adam(agent.parameters(), lr=args.lr, eps=1e-5)

    T = args.num_steps
    own_b = torch.zeros(T, E, N, F)
    intr_b = torch.zeros(T, E, N, K, F)
    mask_b = torch.zeros(T, E, N, K, dtype=torch.bool)
    valid_b = torch.zeros(T, E, N, dtype=torch.bool)  # the aircraft decided at step t
    act_b = torch.zeros(T, E, N, dtype=torch.long)
    logp_b = torch.zeros(T, E, N)
    val_b = torch.zeros(T, E, N)
    rew_b = torch.zeros(T, E, N)
    done_b = torch.zeros(T, E, N, dtype=torch.bool)  # its flight ended in step t

    obs = venv.reset()
    curve, start, update = [], time.time(), 0
    with open(os.path.join(args.out, "curve.csv"), "w", newline="") as f:
        log = csv.writer(f)
        log.writerow(["episode", "update", "wall_s", "return_A", "arrivals_A", "nmac_losses_A", "nmac_total"])
        while len(curve) < args.episodes:
            # Rollout: every deciding aircraft of A is a row.
            for t in range(T):
                own = torch.from_numpy(obs["ownship"])
                intr = torch.from_numpy(obs["intruders"])
                mask = torch.from_numpy(obs["mask"])
                valid = torch.from_numpy(obs["decides"])
                with torch.no_grad():
                    logits, value = agent(own[valid], intr[valid], mask[valid])
                    dist = torch.distributions.Categorical(logits=logits)
                    a = dist.sample()
                actions = torch.ones(E, N, dtype=torch.long)
                actions[valid] = a
                own_b[t], intr_b[t], mask_b[t], valid_b[t], act_b[t] = own, intr, mask, valid, actions
                logp_b[t][valid] = dist.log_prob(a)
                val_b[t][valid] = value
                obs = venv.step(actions.numpy())
                rew_b[t] = torch.from_numpy(obs["reward"])
                done_b[t] = torch.from_numpy(obs["terminated"] | obs["truncated"])
                for rec in venv.finished():
                    fa = rec["fleets"][0]
                    curve.append(rec)
                    log.writerow([len(curve), update, round(time.time() - start, 2), fa["reward_sum"], fa["successes"], fa["nmac_losses"], rec["nmac_total"]])
            # GAE per aircraft slot: a slot decides at consecutive steps while it flies.
            with torch.no_grad():
                own = torch.from_numpy(obs["ownship"])
                valid_next = torch.from_numpy(obs["decides"])
                next_val = torch.zeros(E, N)
                if valid_next.any():
                    next_val[valid_next] = agent(own[valid_next], torch.from_numpy(obs["intruders"])[valid_next], torch.from_numpy(obs["mask"])[valid_next])[1]
                adv = torch.zeros(T, E, N)
                last = torch.zeros(E, N)
                for t in reversed(range(T)):
                    nv, nvalid = (next_val, valid_next) if t == T - 1 else (val_b[t + 1], valid_b[t + 1])
                    cont = (~done_b[t]) & nvalid
                    delta = rew_b[t] + args.gamma * nv * cont - val_b[t]
                    last = delta + args.gamma * args.gae_lambda * cont * last
                    adv[t] = torch.where(valid_b[t], last, torch.zeros_like(last))
                ret = adv + val_b
            # PPO update over the valid rows.
            v = valid_b
            b_own, b_intr, b_mask = own_b[v], intr_b[v], mask_b[v]
            b_act, b_logp, b_adv, b_ret, b_val = act_b[v], logp_b[v], adv[v], ret[v], val_b[v]
            rows = b_act.shape[0]
            for _ in range(args.update_epochs):
                for i in torch.tensor_split(torch.randperm(rows), args.minibatches):
                    logits, value = agent(b_own[i], b_intr[i], b_mask[i])
                    dist = torch.distributions.Categorical(logits=logits)
                    ratio = (dist.log_prob(b_act[i]) - b_logp[i]).exp()
                    a = b_adv[i]
                    a = (a - a.mean()) / (a.std() + 1e-8)
                    pg = torch.max(-a * ratio, -a * ratio.clamp(1 - args.clip_coef, 1 + args.clip_coef)).mean()
                    vf = 0.5 * ((value - b_ret[i]) ** 2).mean()
                    loss = pg + args.vf_coef * vf - args.ent_coef * dist.entropy().mean()
                    opt.zero_grad()
                    loss.backward()
                    nn.utils.clip_grad_norm_(agent.parameters(), 0.5)
                    opt.step()
            update += 1
            recent = curve[-20:]
            if recent:
                print(
                    f"update {update:3d}  episodes {len(curve):4d}  {time.time() - start:6.1f}s  "
                    f"A return {np.mean([r['fleets'][0]['reward_sum'] for r in recent]):7.2f}  "
                    f"arrivals {np.mean([r['fleets'][0]['successes'] for r in recent]):5.2f}  "
                    f"NMACs {np.mean([r['nmac_total'] for r in recent]):5.2f}",
                    flush=True,
                )
    torch.save(agent.state_dict(), os.path.join(args.out, "agent.pt"))
    plot(curve, args.out)


def plot(curve, out):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: curve.csv only")
        return
    ep = np.arange(1, len(curve) + 1)

    def smooth(x, w=20):
        x = np.asarray(x, dtype=float)
        c = np.cumsum(np.insert(x, 0, 0.0))
        return np.array([(c[i + 1] - c[max(0, i + 1 - w)]) / (i + 1 - max(0, i + 1 - w)) for i in range(len(x))])

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for ax, (key, label) in zip(
        axes,
        [("reward_sum", "A's return per episode"), ("successes", "A's arrivals per episode"), ("nmac_losses", "A's NMAC losses per episode")],
    ):
        y = [r["fleets"][0][key] for r in curve]
        ax.plot(ep, y, ".", alpha=0.25, color="tab:blue")
        ax.plot(ep, smooth(y), color="tab:blue")
        ax.set_xlabel("episode")
        ax.set_title(label)
        ax.grid(alpha=0.3)
    fig.suptitle("PPO from Python on skysep.VectorEnv: company A (X) learns, B (Y) flies rule-based")
    fig.tight_layout()
    fig.savefig(os.path.join(out, "curve.png"), dpi=110)
    print(f"wrote {os.path.join(out, 'curve.png')}")


if __name__ == "__main__":
    main()
