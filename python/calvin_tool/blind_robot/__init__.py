"""The blind-robot reference backend: the thesis's pipeline on calvin-tool's outputs.

    python -m calvin_tool.blind_robot pretrain --out OUT --config tiny --run RUN
    python -m calvin_tool.blind_robot probe    --out OUT --run RUN
    python -m calvin_tool.blind_robot fewshot  --out OUT --run RUN

pretrain: next-state MSE on unlabeled windows of the config's length, drawn from the training
split's frames (calvin_tool.data.Frames, a random start offset per recording and epoch), features
as `calvin-tool windows` wrote them, normalized mean/std with OUT/stats.json. probe: the encoder
frozen, its last hidden layer max-pooled over time, one linear layer into CALVIN's 34 tasks,
trained on the training split's labeled windows, accuracy on validation's. fewshot: the same probe
on the N-shot sets of `calvin-tool split`. RUN gets pretrain.json (per-step loss), encoder.pt,
probe.json, fewshot.json. docs/training.md.
"""

# torch is imported on first use (pip install 'calvin-tool[torch]'), so that the package and its
# command line import without it and say what is missing.
_API = ("CONFIGS", "load_config", "pretrain", "probe", "fewshot", "load_encoder")


def __getattr__(name):
    if name in _API:
        from . import train
        return getattr(train, name)
    raise AttributeError(name)


__all__ = list(_API)
