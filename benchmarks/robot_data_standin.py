"""A stand-in for ``example-robot-data`` holding only the URDFs of :data:`fccbf_jax.robots.registry.ROBOTS`
(about 100 kB instead of its 131 MB wheel, over the device machine's 64 MiB limit on what travels), so that
``--robot panda`` runs where the package is not installed (the GPU machine's image). Meshes are left out:
the library reads a URDF's kinematics and inertias only.

    python -m benchmarks.robot_data_standin .erd/site     # here, where example-robot-data is installed
    # there: PYTHONPATH=$PWD/.erd/site python3 -m benchmarks.robust_runs run ...  (run's carry: [".erd"])

``.erd/`` is not tracked (add ``/.erd/`` to ``.git/info/exclude``, then name it in the device call's carry).
"""
from __future__ import annotations

import argparse
import os
import shutil
from importlib import metadata
from pathlib import Path


def build(out: Path) -> list[str]:
    from fccbf_jax.robots.registry import ROBOTS, example_robot_data_dir, urdf_path

    src = Path(example_robot_data_dir())
    version = metadata.version("example-robot-data")
    prefix = Path("cmeel.prefix/share/example-robot-data/robots")
    files = []
    for name in ROBOTS:
        if name == "puma560":      # the library's own, analytic
            continue
        rel = Path(urdf_path(name)).relative_to(src)
        dst = out / prefix / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src / rel, dst)
        files.append(str(prefix / rel))
    info = out / f"example_robot_data-{version}.dist-info"
    info.mkdir(parents=True, exist_ok=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: example-robot-data\nVersion: {version}\n")
    record = files + [f"{info.name}/METADATA", f"{info.name}/RECORD"]
    (info / "RECORD").write_text("".join(f"{f},,\n" for f in record))
    return files


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.robot_data_standin", description=__doc__.split("\n\n")[0])
    ap.add_argument("out", help="the folder to write (a site folder for PYTHONPATH)")
    args = ap.parse_args(argv)
    files = build(Path(args.out))
    size = sum(os.path.getsize(Path(args.out) / f) for f in files)
    print(f"wrote {len(files)} URDFs ({size / 1e3:.0f} kB) and a dist-info to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
