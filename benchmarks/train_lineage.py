"""Re-run any stage of the bundled weights' lineage from its starting weights, with resume.

    python benchmarks/train_lineage.py                 # one JSON line: every stage's command
    python benchmarks/train_lineage.py real3 --run     # train that stage (resumes if stopped)

The stages and their exact commands are the ones the bundled weights record
in their provenance (``gdmvs.weights.read_metadata(...)["provenance"]["stages"]``,
the table in docs/weights.md): ``small`` (the first bundled weights, from
random initialisation), then ``real1`` to ``real5``. Each starts from the
previous stage's ``runs/<stage>/final.safetensors``, except ``real1`` and
``real5``, which started from earlier *bundled* files: those are written
from git history (``runs/init-bundled.safetensors``: the first bundled
weights, commit 2f5ca82; ``runs/init-ship3.safetensors``: the 8700-step
weights, commit dc61002). A stage that was stopped early gets the same
``--max-steps``; a stage whose checkpoint exists resumes (``--resume``), which
gives what an uninterrupted run gives. After ``--run`` the stage's ``log.csv``
is copied to ``docs/figures/data/lineage/<stage>.csv``, where the figures
can be redrawn from.

The code has changed since the early stages ran (the procedural scenes and
the search initialisation among other things), so a re-run follows the
recipe, not the bits; the CPU-hours of each stage are in docs/weights.md.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

from gdmvs.weights import bundled_weights_path, read_metadata

ROOT = Path(__file__).resolve().parents[1]
WEIGHTS_IN_GIT = "src/gdmvs/weights/gdmvs-small-synthetic.safetensors"
# Starting weights that were bundled files: (the name the recorded command uses, the path
# this script writes, the commit that holds them).
FROM_GIT = {
    "runs/init-bundled.safetensors": ("runs/init-bundled.safetensors", "2f5ca82"),
    "gdmvs-small-synthetic.safetensors": ("runs/init-ship3.safetensors", "dc61002"),
}
LOGS = ROOT / "docs" / "figures" / "data" / "lineage"  # each re-run stage's log.csv
_STOPPED = re.compile(r"\(stopped (?:at|after) step (\d+)\)")
_REMARK = re.compile(r"\s*\([^)]*\)")


def stage_name(stage: dict[str, object]) -> str:
    """``small`` for the first bundled weights, else the run folder's name (``real3``)."""
    name = str(stage["stage"])
    return "small" if name == "previous bundled weights" else Path(name).name


def stage_command(stage: dict[str, object]) -> tuple[list[str], int | None]:
    """The recorded command as arguments (remarks dropped), and where it was stopped."""
    text = str(stage["command"])
    stopped = _STOPPED.search(text)
    args = shlex.split(_REMARK.sub("", text))
    return args, int(stopped[1]) if stopped else None


def lineage() -> dict[str, dict[str, object]]:
    """Every stage: ``{"command": [...], "max_steps": N or None, "init": path or None}``."""
    prov = read_metadata(bundled_weights_path())["provenance"]
    out: dict[str, dict[str, object]] = {}
    for stage in prov["stages"]:
        args, stopped = stage_command(stage)
        init = args[args.index("--init-weights") + 1] if "--init-weights" in args else None
        if init in FROM_GIT:
            init = FROM_GIT[init][0]
            args[args.index("--init-weights") + 1] = init
        out[stage_name(stage)] = {"command": args, "max_steps": stopped, "init": init}
    return out


def write_init_from_git(init: str) -> None:
    """Write a starting file that was once bundled from git history, if it is not there."""
    for path, commit in FROM_GIT.values():
        if path == init and not Path(path).exists():
            blob = subprocess.run(
                ["git", "-C", str(ROOT), "show", f"{commit}:{WEIGHTS_IN_GIT}"],
                capture_output=True,
                check=False,
            )
            if blob.returncode != 0:
                raise SystemExit(f"cannot read {WEIGHTS_IN_GIT} at {commit} from git")
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            Path(path).write_bytes(blob.stdout)


def run_command(stage: dict[str, object]) -> list[str]:
    """The arguments that run (or resume) the stage with this Python."""
    args = list(stage["command"])  # type: ignore[call-overload]
    env_free = [a for a in args if not re.fullmatch(r"[A-Z_]+=\S*", a)]
    if env_free[0] == "torchrun":
        cmd = [sys.executable, "-m", "torch.distributed.run", *env_free[1:]]
    else:  # "gdmvs ..."
        cmd = [sys.executable, "-m", "gdmvs", *env_free[1:]]
    if stage["max_steps"] is not None:
        cmd += ["--max-steps", str(stage["max_steps"])]
    out = Path(cmd[cmd.index("--out") + 1])
    if (out / "checkpoint.safetensors").exists():
        cmd.append("--resume")
    return cmd


def main() -> None:
    stages = lineage()
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("stage", nargs="?", choices=list(stages))
    p.add_argument("--run", action="store_true", help="train the stage (else print it)")
    args = p.parse_args()
    if args.stage is None:
        print(json.dumps({"benchmark": "train_lineage", "stages": stages}))
        return
    stage = stages[args.stage]
    if stage["init"] is not None:
        write_init_from_git(str(stage["init"]))
    cmd = run_command(stage)
    print(json.dumps({"benchmark": "train_lineage", "stage": args.stage, "command": cmd}))
    if args.run:
        sys.stdout.flush()
        subprocess.run(cmd, check=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
        # The log goes where the figures read it, so that the repo can keep it.
        out = Path(cmd[cmd.index("--out") + 1])
        LOGS.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(out / "log.csv", LOGS / f"{args.stage}.csv")


if __name__ == "__main__":
    main()
