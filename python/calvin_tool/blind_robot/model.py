"""The thesis's State Embedder: a GPT-2-style decoder-only transformer over continuous states.

FC-in projects each frame's features to d_model (no tokenizer: the values are the embedding),
a learned position embedding is added, then pre-LayerNorm blocks of causal self-attention and a
convolutional feed-forward (a causal Conv1d to ratio x d_model, GeLU, a 1x1 Conv1d back), a final
LayerNorm; a linear head predicts the next frame. Baselines (MLP, LSTM) share the probe interface:
`encode(x) -> [B, T, E]`.
"""

import torch
from torch import nn
from torch.nn import functional as F


class CausalConvFFN(nn.Module):
    """The feed-forward with convolutions in place of the MLP: kernel `k` over time, left-padded
    so that step t sees only steps <= t (the decoder stays causal)."""

    def __init__(self, d, ratio, kernel, dropout):
        super().__init__()
        self.pad = kernel - 1
        self.up = nn.Conv1d(d, ratio * d, kernel)
        self.down = nn.Conv1d(ratio * d, d, 1)
        self.drop = nn.Dropout(dropout)

    def forward(self, x):  # [B, T, d]
        h = F.pad(x.transpose(1, 2), (self.pad, 0))
        return self.drop(self.down(F.gelu(self.up(h))).transpose(1, 2))


class Block(nn.Module):
    def __init__(self, d, heads, ratio, kernel, dropout):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.qkv, self.proj = nn.Linear(d, 3 * d), nn.Linear(d, d)
        self.heads, self.dropout = heads, dropout
        self.ffn = CausalConvFFN(d, ratio, kernel, dropout)
        self.drop = nn.Dropout(dropout)

    def forward(self, x):
        b, t, d = x.shape
        q, k, v = self.qkv(self.ln1(x)).split(d, dim=2)
        q, k, v = (z.view(b, t, self.heads, d // self.heads).transpose(1, 2) for z in (q, k, v))
        a = F.scaled_dot_product_attention(q, k, v, is_causal=True,
                                           dropout_p=self.dropout if self.training else 0.0)
        x = x + self.drop(self.proj(a.transpose(1, 2).reshape(b, t, d)))
        return x + self.ffn(self.ln2(x))


class StateEmbedder(nn.Module):
    def __init__(self, features, d_model=512, layers=8, heads=8, window=1024, ffn_ratio=4,
                 kernel=3, dropout=0.0):
        super().__init__()
        if d_model % heads:
            raise ValueError(f"d_model {d_model} is not a multiple of heads {heads}")
        self.window = window
        self.fc_in = nn.Linear(features, d_model)
        self.pos = nn.Embedding(window, d_model)
        self.blocks = nn.ModuleList(Block(d_model, heads, ffn_ratio, kernel, dropout) for _ in range(layers))
        self.ln_f = nn.LayerNorm(d_model)
        self.head = nn.Linear(d_model, features)
        self.width = d_model

    def encode(self, x):  # [B, T, F] -> [B, T, d_model], the last hidden layer
        t = x.shape[1]
        if t > self.window:
            raise ValueError(f"windows of {t} frames exceed the model's window {self.window}")
        h = self.fc_in(x) + self.pos(torch.arange(t, device=x.device))
        for blk in self.blocks:
            h = blk(h)
        return self.ln_f(h)

    def forward(self, x):  # the prediction of frame t+1 at every step t
        return self.head(self.encode(x))


def next_state_loss(model, x):
    """MSE of the predictions for steps 1..T-1, every feature weighted equally."""
    return F.mse_loss(model(x)[:, :-1], x[:, 1:])


class MLPBaseline(nn.Module):
    """Per-frame MLP (the thesis's MLP baseline); pooled over time by the probe."""

    def __init__(self, features, d_model=256, layers=2, **_):
        super().__init__()
        mods, d = [], features
        for _ in range(layers):
            mods += [nn.Linear(d, d_model), nn.GELU()]
            d = d_model
        self.net, self.width = nn.Sequential(*mods), d_model

    def encode(self, x):
        return self.net(x)


class LSTMBaseline(nn.Module):
    def __init__(self, features, d_model=256, layers=2, **_):
        super().__init__()
        self.lstm, self.width = nn.LSTM(features, d_model, layers, batch_first=True), d_model

    def encode(self, x):
        return self.lstm(x)[0]


def pool(h, how):
    """[B, T, E] -> [B, E]: max over time (the thesis's choice), mean, or the last step."""
    if how == "max":
        return h.max(dim=1).values
    if how == "mean":
        return h.mean(dim=1)
    if how == "last":
        return h[:, -1]
    raise ValueError(f"pool must be max, mean or last, not {how!r}")


class Classifier(nn.Module):
    """An encoder (frozen for a probe, trained for a baseline), pooled, then one linear layer."""

    def __init__(self, encoder, classes, pooling="max"):
        super().__init__()
        self.encoder, self.pooling = encoder, pooling
        self.linear = nn.Linear(encoder.width, classes)

    def forward(self, x):
        return self.linear(pool(self.encoder.encode(x), self.pooling))
