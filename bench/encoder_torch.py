#!/usr/bin/env python3
"""PyTorch counterpart of `bench encoder` (comparison only; the product never runs Python).

One COSTA encoder training step (Eq. 7) at an env's sizes, as `bench encoder` measures it:
per task a meta-batch of 8 contexts of 300 transitions drawn from a synthetic dataset of
20000 transitions (state ~ N(0, 1), action ~ U(-1, 1), cost ~ Bernoulli(0.1)), with a
precomputed relabelling table of costs per (labelling task, data task) (Bernoulli(0.1));
the authors' encoder variant (one ReLU trunk [width, 128, 64, 32, 16, latent + 1], softmax
attention over the transitions, tanh on z), latent 16; L_dml (Eq. 4) over all pairs of the
meta-batch's embeddings, L_cc (Eq. 5) for every ordered task pair (positives: task j's
contexts relabelled by task i, negatives: task i's relabelled by task j; each relabelled set
embedded once, as ours), L_dec (Eq. 6: BCE of
each transition's cost from (s, a, s', z) by a ReLU decoder [.., 128, 64, 32, 16, 1]);
weights alpha_dml 1, alpha_cc 0.1, alpha_dec 1; lambda1 = lambda2 = 1, p = 2, eps = 0.1; AdamW
lr 1e-4, weight decay 0.01. Context sampling is inside the timed step, as in ours.

Prints `encoder sizes=<s> tasks=<t> threads=<n> dtype=<d> <steps/s> steps/s`.
Usage: encoder_torch.py [--sizes ant-dir|cheetah-walk] [--threads 1] [--steps 30] [--dtype fp32|bf16]
"""
import argparse
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

SIZES = {"ant-dir": (29, 8, 3, 0.1), "cheetah-walk": (21, 6, 2, 0.1)}  # obs, act, tasks, alpha_cc
LATENT, N, M, LEN = 16, 300, 8, 20_000
LAMBDA1 = LAMBDA2 = 1.0
EPS, ALPHA_DML, ALPHA_DEC = 0.1, 1.0, 1.0


def mlp(sizes):
    layers = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--sizes", choices=list(SIZES), default="ant-dir")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--dtype", choices=["fp32", "bf16"], default="fp32")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    obs, act, tasks, alpha_cc = SIZES[args.sizes]
    width = 2 * obs + act + 1  # [s, a, s', c]: the cost is the last column
    data = [torch.cat([torch.randn(LEN, obs), torch.rand(LEN, act) * 2 - 1, torch.randn(LEN, obs),
                       (torch.rand(LEN, 1) < 0.1).float()], 1) for _ in range(tasks)]
    table = [[(torch.rand(LEN) < 0.1).float() for _ in range(tasks)] for _ in range(tasks)]
    trunk = mlp([width, 128, 64, 32, 16, LATENT + 1])
    decoder = mlp([width - 1 + LATENT, 128, 64, 32, 16, 1])
    opt = torch.optim.AdamW(list(trunk.parameters()) + list(decoder.parameters()), lr=1e-4,
                            weight_decay=0.01)

    def encode(ctx):  # (M, N, width) -> (M, LATENT)
        out = trunk(ctx)
        values, logits = out[..., :LATENT], out[..., LATENT]
        return torch.tanh((values * torch.softmax(logits, -1).unsqueeze(-1)).sum(1))

    def repel(d2, lam):  # p = 2: lambda / (d^2 + eps)
        return lam / (d2 + EPS)

    def step():
        idx = [torch.randint(0, LEN, (M, N)) for _ in range(tasks)]
        ctx = [data[t][idx[t]] for t in range(tasks)]

        def relabelled(i, j):  # task j's contexts with task i's costs
            c = ctx[j].clone()
            c[..., -1] = table[i][j][idx[j]]
            return c

        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.dtype == "bf16"):
            z = [encode(c).float() for c in ctx]
            allz = torch.cat(z, 0)
            labels = torch.arange(tasks).repeat_interleave(M)
            i, j = torch.triu_indices(len(labels), len(labels), 1)
            d2 = (allz[i] - allz[j]).pow(2).sum(-1)
            same = (labels[i] == labels[j]).float()
            dml = (same * d2 + (1 - same) * repel(d2, LAMBDA1)).mean()
            # Each relabelled set once: (a, b)'s positives are (b, a)'s negatives.
            pairs = [(a, b) for a in range(tasks) for b in range(tasks) if a != b]
            rel = {pair: encode(relabelled(*pair)).float() for pair in pairs}
            cc_terms = []
            for a, b in pairs:
                pos, neg = rel[(a, b)], rel[(b, a)]
                cc_terms.append(((z[a] - pos).pow(2).sum(-1)
                                 + repel((z[a] - neg).pow(2).sum(-1), LAMBDA2)).mean())
            cc = torch.stack(cc_terms).mean()
            rows = torch.cat(ctx, 0)
            x = torch.cat([rows[..., :-1], allz.unsqueeze(1).expand(-1, N, -1)], -1)
            dec = F.binary_cross_entropy_with_logits(decoder(x).float().squeeze(-1), rows[..., -1])
            loss = ALPHA_DML * dml + alpha_cc * cc + ALPHA_DEC * dec
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    for _ in range(3):
        step()
    t0 = time.perf_counter()
    for _ in range(args.steps):
        step()
    rate = args.steps / (time.perf_counter() - t0)
    print(f"encoder sizes={args.sizes} tasks={tasks} threads={args.threads} dtype={args.dtype} "
          f"{rate:.2f} steps/s")


if __name__ == "__main__":
    main()
