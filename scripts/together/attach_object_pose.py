"""Join a first-stage model and an object-pose model into one checkpoint (``model.object_pose``).

    python scripts/together/attach_object_pose.py PARTS OBJECT DEST [KEY=VALUE ...]

PARTS: the first stage (a run, a step folder or a shipped name, e.g. ``mating_contact``);
OBJECT: a run trained on whole objects (``bin/train --config mating_object``) or a joined checkpoint
(e.g. the shipped ``mating_object``: its object stage is taken); DEST: the folder
written, readable by ``bin/eval --workdir DEST``. ``KEY=VALUE`` entries change its config.
"""
import sys

from jax_assembly.train import attach_object_pose

if __name__ == "__main__":
    if len(sys.argv) < 4 or sys.argv[1] in ("-h", "--help"):
        print(__doc__)
        raise SystemExit(0 if sys.argv[1:2] in (["-h"], ["--help"]) else 2)
    print(attach_object_pose(sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4:]))
