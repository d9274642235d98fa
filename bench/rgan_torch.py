"""The first network of `cargo bench -p volgrasp-rgan` (the `rgan.train` defaults: width 16,
latent 512, hidden 512, LSTM, 32³) in PyTorch on the CPU, timed the same way: one training
step as `rgan.train`'s `train_step` takes it (the discriminator's, then the generator's on
the occupied-weighted cross-entropy plus 0.05 x the adversarial term; Adam with beta1 0.5,
eps 1e-8) at batch 8 of 5 views, and inference per object.

    bench/.venv/bin/pip install torch==2.15.0
    cargo bench -p volgrasp-rgan && bench/.venv/bin/python bench/rgan_torch.py
"""
import os
import statistics
import time

import torch
from torch import nn

torch.set_num_threads(os.cpu_count())
torch.manual_seed(1)
W, LATENT, HIDDEN, M = 16, 512, 512, 32


def conv(i, o, halve):
    return nn.Conv3d(i, o, 4, 2, 1) if halve else nn.Conv3d(i, o, 3, 1, 1)


def up(i, o, double):
    return nn.ConvTranspose3d(i, o, 4, 2, 1) if double else nn.ConvTranspose3d(i, o, 3, 1, 1)


class Generator(nn.Module):
    def __init__(self):
        super().__init__()
        widths = [1, W, 2 * W, 4 * W, 8 * W, 8 * W]
        layers = []
        for i in range(5):
            layers += [conv(widths[i], widths[i + 1], i != 3), nn.BatchNorm3d(widths[i + 1]), nn.LeakyReLU(0.2)]
        self.encoder = nn.Sequential(*layers)
        self.fc = nn.Sequential(nn.Linear(8 * W * 8, LATENT), nn.LeakyReLU(0.2), nn.Linear(LATENT, LATENT), nn.LeakyReLU(0.2))
        self.lstm = nn.LSTM(LATENT, HIDDEN, batch_first=True)
        layers = [up(HIDDEN // 8, 8 * W, True), nn.BatchNorm3d(8 * W), nn.ReLU()]
        c = 8 * W
        for i in range(4):
            double = i < 2
            n = max(c // 2, W) if double else c
            layers += [up(c, n, double), nn.BatchNorm3d(n), nn.ReLU()]
            c = n
        last = max(c // 2, 1)
        layers += [up(c, last, True), nn.BatchNorm3d(last), nn.ReLU(), nn.Conv3d(last, 1, 3, 1, 1)]
        self.decoder = nn.Sequential(*layers)

    def forward(self, views):
        b, n = views.shape[:2]
        f = self.encoder(views.reshape(b * n, 1, M, M, M)).reshape(b * n, -1)
        f = self.fc(f).reshape(b, n, -1)
        _, (h, _) = self.lstm(f)
        return self.decoder(h[-1].reshape(b, -1, 2, 2, 2)).reshape(b, M, M, M)


class Discriminator(nn.Module):
    def __init__(self):
        super().__init__()
        widths = [1, W, 2 * W, 4 * W, 8 * W, 8 * W]
        layers = []
        for i in range(5):
            layers += [conv(widths[i], widths[i + 1], i < 4), nn.ReLU()]
        layers += [nn.Conv3d(8 * W, 1, 2), nn.Sigmoid()]
        self.net = nn.Sequential(*layers)

    def forward(self, grids):
        return self.net(grids.reshape(grids.shape[0], 1, M, M, M)).reshape(-1)


def median_ms(runs, f):
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        f()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


g, d = Generator(), Discriminator()
count = lambda m: sum(p.numel() for p in m.parameters())
print(f"network: generator {count(g)} parameters, discriminator {count(d)}; {torch.get_num_threads()} threads")
views = (torch.rand(8, 5, M, M, M) < 0.05).float()
truth = (torch.rand(8, M, M, M) < 0.2).float()
# rgan.train's Adam: beta1 0.5, eps 1e-8; step sizes 1e-3 (G) and 1e-4 (D).
adam = lambda params, lr: torch.optim.Adam(params, lr, betas=(0.5, 0.999), eps=1e-8)
opt_g, opt_d = adam(g.parameters(), 1e-3), adam(d.parameters(), 1e-4)
OCCUPIED_WEIGHT, ADVERSARIAL_WEIGHT = 2.0, 0.05


def weighted_bce(logits, truth):
    """rgan.train's reconstruction loss: cross-entropy on logits, occupied voxels weighted."""
    softplus_neg = torch.log1p(torch.exp(-logits.abs())) + (-logits).clamp_min(0)
    weight = truth * (OCCUPIED_WEIGHT - 1) + 1
    return ((1 - truth) * logits + weight * softplus_neg).mean()


def step():
    """rgan.train's train_step: the discriminator's step, then the generator's."""
    logits = g(views)
    reconstruction = weighted_bce(logits, truth)
    d_loss = d(torch.sigmoid(logits).detach()).mean() - d(truth).mean()
    opt_d.zero_grad()
    d_loss.backward()
    opt_d.step()
    real = d(truth).mean().detach()
    adversarial = real - d(torch.sigmoid(logits)).mean()
    loss = reconstruction + ADVERSARIAL_WEIGHT * adversarial
    opt_g.zero_grad()
    loss.backward()
    opt_g.step()


step()
train_ms = median_ms(5, step)
g.eval()
one = (torch.rand(1, 5, M, M, M) < 0.05).float()
eight = (torch.rand(8, 5, M, M, M) < 0.05).float()
with torch.no_grad():
    torch.sigmoid(g(one))
    single_ms = median_ms(7, lambda: torch.sigmoid(g(one)))
    batched_ms = median_ms(5, lambda: torch.sigmoid(g(eight))) / 8
print(f"PyTorch {torch.__version__}: train step (G + D, batch 8, 5 views) {train_ms:.0f} ms")
print(f"PyTorch {torch.__version__}: inference per object {single_ms:.1f} ms at batch 1, {batched_ms:.1f} ms at batch 8")
