"""python -m calvin_tool.blind_robot pretrain|probe|fewshot --out OUT --run RUN [--config tiny|thesis|FILE]"""

import argparse
import json
import sys

from ..data import OutputError


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m calvin_tool.blind_robot",
                                description="The thesis's blind-robot pipeline on calvin-tool's outputs "
                                            "(docs/training.md).")
    sub = p.add_subparsers(dest="command", required=True)
    for name, help_ in [("pretrain", "next-state pretraining of the State Embedder on unlabeled windows"),
                        ("probe", "a linear probe of the frozen encoder on the labeled windows"),
                        ("fewshot", "the linear probe on the N-shot sets of `calvin-tool split`")]:
        c = sub.add_parser(name, help=help_)
        c.add_argument("--out", required=True, help="OUT of calvin-tool windows + stats (+ split)")
        c.add_argument("--run", required=True, help="folder for the checkpoint and the metrics")
        c.add_argument("--config", default="thesis", help="thesis (default), tiny, or a JSON file")
        c.add_argument("--seed", type=int, default=0)
        c.add_argument("--device", default="auto", help="auto (CUDA if present), cpu, cuda, cuda:1, ...")
        c.add_argument("--steps", type=int,
                       help="optimizer steps (default: the config's epochs); bounds a run's time"
                            + ("" if name == "pretrain" else ", for each probe trained"))
        if name != "pretrain":
            c.add_argument("--encoder", default="pretrained", choices=["pretrained", "mlp", "lstm", "transformer"],
                           help="the pretrained encoder of RUN (frozen), or a baseline trained from scratch")
        if name == "probe":
            c.add_argument("--shuffle-labels", action="store_true",
                           help="the control: train on permuted labels (accuracy should fall to chance)")
        if name == "fewshot":
            c.add_argument("--n", type=int, action="append", help="N (repeatable; default 1 2 4)")
            c.add_argument("--split-seed", type=int, action="append", help="split seeds (default 0)")
    a = p.parse_args(argv)
    try:
        from .train import fewshot, pretrain, probe
    except ImportError as e:
        print(f"calvin_tool.blind_robot needs torch ({e}): pip install 'calvin-tool[torch]'", file=sys.stderr)
        return 2
    log = lambda m: print(m, file=sys.stderr)
    try:
        if a.command == "pretrain":
            doc = pretrain(a.out, a.run, a.config, a.steps, a.seed, a.device, log)
            k = max(1, len(doc["loss"]) // 10)
            log(f"wrote {a.run}/pretrain.json and encoder.pt: {doc['steps']} steps, loss "
                f"{sum(doc['loss'][:k]) / k:.5f} -> {sum(doc['loss'][-k:]) / k:.5f} (first/last 10 %)")
        elif a.command == "probe":
            doc = probe(a.out, a.run, a.config, a.seed, a.device, a.shuffle_labels, a.encoder, a.steps)
            log(f"probe ({a.encoder}{', shuffled labels' if a.shuffle_labels else ''}): validation accuracy "
                f"{doc['val_accuracy']:.3f} on {doc['val_windows']} windows (train {doc['train_accuracy']:.3f}, "
                f"{doc['steps']} steps)")
        else:
            doc = fewshot(a.out, a.run, a.config, a.seed, a.device, a.n or [1, 2, 4], a.split_seed or [0], a.encoder,
                          a.steps)
            log("few-shot validation accuracy: " + json.dumps(doc["val_accuracy"]))
    except OutputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
