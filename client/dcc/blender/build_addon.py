"""Build the add-on's installable zip (standard library only):

    python client/dcc/blender/build_addon.py -o dist/nbvh_blender.zip               # Install from Disk, any 4.2+
    python client/dcc/blender/build_addon.py --extension -o dist/nbvh_blender-ext.zip

The default zip holds the ``nbvh_blender/`` folder (a legacy add-on: bl_info). ``--extension`` lays the same files
at the zip's root with ``blender_manifest.toml``, as Blender 4.2+ extensions are. Neither vendors the SDK (see
nbvh_blender/sdk.py). Entries carry a fixed date, so the same sources give the same bytes."""

from __future__ import annotations

import argparse
import sys
import zipfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
PACKAGE = HERE / "nbvh_blender"
MANIFEST = "blender_manifest.toml"
FIXED_DATE = (2024, 1, 1, 0, 0, 0)


def addon_files() -> list[Path]:
    return sorted(
        p for p in PACKAGE.rglob("*") if p.is_file() and "__pycache__" not in p.parts and p.suffix in {".py", ".toml"}
    )


def build(out: Path, extension: bool = False) -> list[str]:
    """Write the zip to ``out``; returns its entry names."""
    out.parent.mkdir(parents=True, exist_ok=True)
    names = []
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as zf:
        for path in addon_files():
            rel = path.relative_to(PACKAGE).as_posix()
            if not extension and rel == MANIFEST:
                continue
            name = rel if extension else f"{PACKAGE.name}/{rel}"
            info = zipfile.ZipInfo(name, FIXED_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, path.read_bytes())
            names.append(name)
    return names


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("-o", "--output", type=Path, default=Path("dist/nbvh_blender.zip"))
    parser.add_argument("--extension", action="store_true", help="a Blender 4.2+ extension (manifest at the root)")
    args = parser.parse_args(argv)
    names = build(args.output, args.extension)
    print(f"{args.output}: {len(names)} files", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
