#!/usr/bin/env python3
"""PyTorch twin of fiveshot's Stage II models (models/src/stage2.rs), for the side-by-side
benchmark only (dev tool; needs torch). Same shapes, same layers, same loss; prints JSON:

    {"train_samples_per_s": ..., "infer_ms_p50": ..., "infer_ms_p99": ..., "params": ...}

Usage: stage2_torch.py --vision-tokens 16 --vision-dim 1280 --text-dim 384 --proprio-dim 15 \
           --action-dim 8 --code-dim 64 --batch 32 --train-steps 20 --infer-steps 200
"""
import argparse
import json
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


class Block(nn.Module):
    def __init__(self, w, heads, dropout):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(w), nn.LayerNorm(w)
        self.qkv, self.out = nn.Linear(w, 3 * w), nn.Linear(w, w)
        self.mlp = nn.Sequential(nn.Linear(w, 4 * w), nn.GELU(approximate="tanh"), nn.Linear(4 * w, w))
        self.heads, self.drop = heads, nn.Dropout(dropout)

    def forward(self, x, mask):
        b, t, w = x.shape
        q, k, v = self.qkv(self.ln1(x)).view(b, t, 3, self.heads, w // self.heads).unbind(2)
        q, k, v = (y.transpose(1, 2) for y in (q, k, v))
        att = (q @ k.transpose(-1, -2)) / (w // self.heads) ** 0.5 + mask
        y = (self.drop(att.softmax(-1)) @ v).transpose(1, 2).reshape(b, t, w)
        x = x + self.drop(self.out(y))
        return x + self.drop(self.mlp(self.ln2(x)))


class Trunk(nn.Module):
    def __init__(self, w, layers, heads, dropout):
        super().__init__()
        self.blocks = nn.ModuleList(Block(w, heads, dropout) for _ in range(layers))
        self.ln = nn.LayerNorm(w)

    def forward(self, x):
        t = x.shape[1]
        mask = torch.triu(torch.full((t, t), -1e9), 1)
        for b in self.blocks:
            x = b(x, mask)
        return self.ln(x)


class ObsTokens(nn.Module):
    def __init__(self, c):
        super().__init__()
        w = c.width
        self.c = c
        q = c.pool_queries
        self.vision_proj, self.pool_score = nn.Linear(c.vision_dim, w), nn.Linear(w, q, bias=False)
        self.vision_pos = nn.Parameter(torch.randn(c.cameras, c.vision_tokens, w) * 0.02)
        self.camera = nn.Parameter(torch.randn(c.cameras * q, w) * 0.02)
        if c.task_tokens:
            self.task_proj = nn.Linear(c.task_dim, w)
            self.task_embed = nn.Parameter(torch.randn(c.task_tokens, w) * 0.02)
        self.proprio = nn.Sequential(nn.Linear(c.proprio_dim, w), nn.GELU(approximate="tanh"), nn.Linear(w, w))
        self.text = nn.Linear(c.text_dim, w)
        self.readout = nn.Parameter(torch.randn(1, 1, w) * 0.02)
        self.time = nn.Parameter(torch.randn(c.history, 1, w) * 0.02)

    def forward(self, vision, text, proprio, task):
        b, l, cams, n, dv = vision.shape
        v = (self.vision_proj(vision.reshape(b * l, cams, n, dv)) + self.vision_pos).reshape(b * l * cams, n, -1)
        score = self.pool_score(F.gelu(v, approximate="tanh")).softmax(1)
        pooled = (score.transpose(1, 2) @ v).reshape(b, l, cams * self.c.pool_queries, -1) + self.camera
        toks = [pooled]
        if self.c.task_tokens:
            toks.append(self.task_proj(task) + self.task_embed)
        p = self.proprio(proprio).unsqueeze(2)
        r = self.readout.expand(b, l, 1, -1)
        step = torch.cat(toks + [p, r], 2) + self.time
        return self.text(text).unsqueeze(1), step.reshape(b, -1, step.shape[-1])


class Stage2(nn.Module):
    def __init__(self, c):
        super().__init__()
        w = c.width
        self.c = c
        self.p_obs, self.p_ln = ObsTokens(c), nn.LayerNorm(w)
        self.p_trunk = Trunk(w, c.prior_layers, c.heads, 0.1)
        self.head1 = nn.Linear(w, 16)
        self.z1 = nn.Embedding(16, w)
        self.head2 = nn.Sequential(nn.Linear(2 * w, w), nn.GELU(approximate="tanh"), nn.Linear(w, 16))
        self.a_obs, self.a_ln = ObsTokens(c), nn.LayerNorm(w)
        self.skill = nn.Linear(c.code_dim, w)
        self.a_trunk = Trunk(w, c.policy_layers, c.heads, 0.1)
        self.head = nn.Sequential(nn.Linear(w, 2 * w), nn.GELU(approximate="tanh"), nn.Linear(2 * w, c.horizon * c.action_dim))
        self.register_buffer("codebook", torch.randn(2, 16, c.code_dim))

    def prior_feature(self, vision, text, proprio, task):
        pre, steps = self.p_obs(vision, text, proprio, task)
        return self.p_trunk(self.p_ln(torch.cat([pre, steps], 1)))[:, -1]

    def policy(self, vision, text, proprio, task, z):
        pre, steps = self.a_obs(vision, text, proprio, task)
        skill = self.skill(self.codebook[0][z[:, 0]] + self.codebook[1][z[:, 1]]).unsqueeze(1)
        h = self.a_trunk(self.a_ln(torch.cat([pre, skill, steps], 1)))[:, -1]
        return self.head(h).reshape(-1, self.c.horizon, self.c.action_dim)

    def loss(self, vision, text, proprio, task, actions, labels):
        h = self.prior_feature(vision, text, proprio, task)
        l1 = self.head1(h)
        l2 = self.head2(torch.cat([h, self.z1(labels[:, 0])], 1))
        ce = F.cross_entropy(l1, labels[:, 0]) + F.cross_entropy(l2, labels[:, 1])
        with torch.no_grad():
            s1 = torch.multinomial(l1.softmax(-1), 1)[:, 0]
            s2 = torch.multinomial(self.head2(torch.cat([h, self.z1(s1)], 1)).softmax(-1), 1)[:, 0]
        mean = self.policy(vision, text, proprio, task, torch.stack([s1, s2], 1))
        return ce + 0.5 / 0.01 * F.mse_loss(mean, actions)

    @torch.no_grad()
    def act(self, vision, text, proprio, task):
        h = self.prior_feature(vision, text, proprio, task)
        z1 = self.head1(h).argmax(-1)
        z2 = self.head2(torch.cat([h, self.z1(z1)], 1)).argmax(-1)
        return self.policy(vision, text, proprio, task, torch.stack([z1, z2], 1))


def main():
    ap = argparse.ArgumentParser()
    for k, v in dict(vision_tokens=16, vision_dim=1280, text_dim=384, proprio_dim=15, action_dim=8, code_dim=64,
                     cameras=2, history=2, horizon=10, width=128, pool_queries=4, task_tokens=4, task_dim=128, heads=4, prior_layers=2, policy_layers=3,
                     batch=32, train_steps=20, infer_steps=200, threads=2).items():
        ap.add_argument("--" + k.replace("_", "-"), type=int, default=v)
    c = ap.parse_args()
    torch.set_num_threads(c.threads)
    torch.manual_seed(0)
    m = Stage2(c)
    opt = torch.optim.AdamW(m.parameters(), lr=3e-4, weight_decay=1e-4)

    def batch(b):
        return (torch.randn(b, c.history, c.cameras, c.vision_tokens, c.vision_dim), torch.randn(b, c.text_dim),
                torch.randn(b, c.history, c.proprio_dim), torch.randn(b, c.history, c.task_tokens, c.task_dim),
                torch.randn(b, c.horizon, c.action_dim),
                torch.randint(0, 16, (b, 2)))

    data = batch(c.batch)
    m.train()
    for i in range(c.train_steps + 3):
        if i == 3:
            t0 = time.perf_counter()
        opt.zero_grad()
        m.loss(*data).backward()
        torch.nn.utils.clip_grad_norm_(m.parameters(), 1.0)
        opt.step()
    train = c.train_steps * c.batch / (time.perf_counter() - t0)
    m.eval()
    v, t, p, k, _, _ = batch(1)
    lat = []
    for i in range(c.infer_steps + 10):
        s = time.perf_counter()
        m.act(v, t, p, k)
        if i >= 10:
            lat.append((time.perf_counter() - s) * 1e3)
    lat.sort()
    params = sum(x.numel() for x in m.parameters())
    print(json.dumps({"train_samples_per_s": train, "infer_ms_p50": lat[len(lat) // 2],
                      "infer_ms_p99": lat[int(len(lat) * 0.99) - 1], "params": params,
                      "torch": torch.__version__}))


if __name__ == "__main__":
    main()
