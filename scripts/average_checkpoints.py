"""Average the weights of checkpoints of one config (a crude SWA) into a new checkpoint:

    .venv/bin/python scripts/average_checkpoints.py OUT.pt A.pt B.pt [...] [--note "what they are"]

The checkpoint shipped on 2026-12-14 from 00:45 to 03:15 was the average of run 13's epochs 2 and 4 (MODEL_CARD.md
says what is shipped now). Floating-point tensors (weights and BatchNorm statistics) are averaged in float64; integer
ones (BatchNorm's batch counter) are taken from the first checkpoint. Checkpoints of another config are refused.
"""

from __future__ import annotations

import argparse
import sys

from dvlo.checkpoint import load_checkpoint, save_checkpoint
from dvlo.errors import DvloInputError


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out")
    ap.add_argument("inputs", nargs="+")
    ap.add_argument("--note", action="append", default=None, help="one per input: what it is (kept in the file)")
    args = ap.parse_args()
    if args.note and len(args.note) != len(args.inputs):
        ap.error(f"{len(args.note)} --note for {len(args.inputs)} checkpoints")  # exit 2
    model = load_checkpoint(args.inputs[0])[0]
    # each file read once; another config is refused, naming the fields
    others = [load_checkpoint(path, expected_config=model.config)[0] for path in args.inputs[1:]]
    states = [m.state_dict() for m in (model, *others)]
    mean = {
        k: (sum(s[k].double() for s in states) / len(states)).to(v.dtype) if v.is_floating_point() else v
        for k, v in states[0].items()
    }
    model.load_state_dict(mean)
    save_checkpoint(args.out, model, {"averaged": args.note or args.inputs})
    print(f"wrote {args.out}: the mean of {len(states)} checkpoints")


if __name__ == "__main__":
    try:
        main()
    except DvloInputError as e:  # a missing or mismatched checkpoint: one line, exit 2
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
