"""Write the QP stress corpus: MPC states whose QPs (49) the solver must get right.

The states and their classes are described in ``auvjax.corpus``; the QPs are rebuilt from them
where they are used (tests/test_corpus.py, experiments/qp_anchors.py); the file also holds their
ProxSuite references (``corpus.references``).

    python experiments/stress_corpus.py                    # writes tests/data/stress_corpus.npz
    python experiments/stress_corpus.py --references-only  # new references for the stored states
"""

from __future__ import annotations

import os

from auvjax import cli

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "data", "stress_corpus.npz")


def main(argv=None):
    ap = cli.script_parser(__doc__)
    ap.add_argument("--out", default=OUT, help="the .npz to write (default: tests/data/stress_corpus.npz)")
    ap.add_argument("--references-only", action="store_true",
                    help="keep the states of the existing --out file (recorded ones depend on the solver) and "
                         "make only their ProxSuite references again")
    args = ap.parse_args(argv)
    if args.references_only and not os.path.isfile(args.out):
        ap.error(f"--references-only: no corpus {args.out!r} to read")
    cli.fuse_small_loops()
    cli.compilation_cache()
    import jax

    jax.config.update("jax_enable_x64", True)
    from auvjax import corpus, io
    from auvjax.closedloop import MPC_QP

    data = corpus.load(args.out) if args.references_only else corpus.generate()
    data["x_ref"], data["relaxed"] = corpus.references(corpus.qps(data), MPC_QP.penalty)
    io.write_npz(args.out, **data)
    counts = ", ".join(f"{c} {int((data['cls'] == i).sum())}" for i, c in enumerate(corpus.CLASSES))
    print(f"wrote {args.out}: {data['cls'].size} states ({counts}), {int(data['relaxed'].sum())} relaxed references")


if __name__ == "__main__":
    main()
