"""Build steps that pyproject.toml cannot express declaratively.

* The four layer folders are mapped onto one import namespace, ``nbvh.*``.
* Protobuf modules are generated from ``proto/**/*.proto`` at build time (never edited, never committed).
* The engine's native code (SAH BVH builder, fused CPU kernels, subdivision) is compiled as pybind11 extensions.
  They ship in every wheel (a few hundred kB, importable without torch), so there is one wheel, not one per layer.
* The C++ runtime (client/runtime, the SDK's fast path) is built with CMake and shipped as
  ``nbvh/client/query/lib/libnbvh_runtime.so``, where client/query/native.py looks first. Editable installs skip it
  (development uses build/runtime, from scripts/build_runtime.sh, so a stale copy never shadows it); without CMake
  or without client/runtime (the images' build context) the wheel goes without it and queries take the onnxruntime
  path, unless NBVH_REQUIRE_RUNTIME=1 makes that an error.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

from pybind11.setup_helpers import Pybind11Extension
from setuptools import setup
from setuptools.command.build_ext import build_ext
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent

try:  # setuptools >= 69 ends an editable install on an "Editable installation." note about folders named like the
    # package shadowing it; nbvh.* is mapped onto the layer folders, and the root holds no nbvh/ folder.
    from setuptools.warnings import InformationOnly

    warnings.simplefilter("ignore", InformationOnly)
except ImportError:  # older setuptools: no such note
    pass
LAYERS = {"proto": "proto", "client": "client", "worker": "worker", "server": "server"}


def _packages() -> tuple[list[str], dict[str, str]]:
    packages: list[str] = []
    package_dir: dict[str, str] = {}
    for layer, folder in LAYERS.items():
        base = ROOT / folder
        for init in sorted(base.rglob("__init__.py")):
            rel = init.parent.relative_to(base)
            name = ".".join(("nbvh", layer, *rel.parts)) if rel.parts else f"nbvh.{layer}"
            packages.append(name)
        package_dir[f"nbvh.{layer}"] = folder
    return packages, package_dir


def generate_protos() -> None:
    """Compile every .proto under proto/ into *_pb2.py beside it, importable as nbvh.proto.*."""
    import grpc_tools
    from grpc_tools import protoc  # build-time dependency (pyproject build-system.requires)

    protos = sorted(str(p.relative_to(ROOT)) for p in (ROOT / "proto").rglob("*.proto"))
    if not protos:
        return
    include = str(Path(grpc_tools.__file__).parent / "_proto")
    out = ROOT / "build" / "protogen"
    out.mkdir(parents=True, exist_ok=True)
    # The virtual path "nbvh/proto=proto" makes generated imports read "from nbvh.proto.nbvh.v1 import ...".
    args = [
        "protoc",
        f"-I{include}",
        "-Inbvh/proto=proto",
        f"--python_out={out}",
        f"--pyi_out={out}",
        f"--grpc_python_out={out}",
        *protos,
    ]
    cwd = os.getcwd()
    os.chdir(ROOT)
    try:
        if protoc.main(args) != 0:
            raise RuntimeError(f"protoc failed: {' '.join(args)}")
    finally:
        os.chdir(cwd)
    for generated in (out / "nbvh" / "proto").rglob("*_pb2*.py*"):
        target = ROOT / "proto" / generated.relative_to(out / "nbvh" / "proto")
        target.write_bytes(generated.read_bytes())


class BuildPyWithProtos(build_py):
    def run(self) -> None:
        generate_protos()
        super().run()


RUNTIME_SOURCE = ROOT / "client" / "runtime"
RUNTIME_LIBRARY = "libnbvh_runtime.so"
RUNTIME_PACKAGE_DIR = ("nbvh", "client", "query", "lib")  # client/query/native.py looks here first


class BuildExtWithRuntime(build_ext):
    """The pybind11 extensions, then the C++ runtime's shared library (CMake) into the package."""

    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False) or self.inplace:
            return
        library = self._build_runtime()
        if library is not None:
            target = Path(self.build_lib, *RUNTIME_PACKAGE_DIR, RUNTIME_LIBRARY)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(library, target)  # the file itself, not the soname links: a wheel holds no links
            self._runtime_output = str(target)

    def get_outputs(self) -> list[str]:
        extra = getattr(self, "_runtime_output", None)
        return super().get_outputs() + ([extra] if extra else [])

    def _build_runtime(self) -> Path | None:
        required = os.environ.get("NBVH_REQUIRE_RUNTIME") == "1"
        cmake = shutil.which("cmake")
        why = (
            "client/runtime is not in the source tree"
            if not (RUNTIME_SOURCE / "CMakeLists.txt").is_file()
            else "cmake not found"
            if cmake is None
            else ""
        )
        if why:
            if required:
                raise RuntimeError(f"NBVH_REQUIRE_RUNTIME=1 but the C++ runtime cannot be built: {why}")
            print(f"nbvh: {why}; the wheel has no native runtime (queries use onnxruntime)", file=sys.stderr)
            return None
        assert cmake is not None
        build = Path(self.build_temp).resolve() / "runtime"
        # The library alone: no tests, no Embree adapter (their dependencies are the C++ developer's, not pip's).
        configure = [cmake, "-S", str(RUNTIME_SOURCE), "-B", str(build), "-DCMAKE_BUILD_TYPE=Release"]
        configure += ["-DNBVH_BUILD_TESTS=OFF", "-DNBVH_WITH_EMBREE=OFF"]
        jobs = str(os.cpu_count() or 2)
        compile_ = [cmake, "--build", str(build), "--target", "nbvh_runtime_shared", "-j", jobs]
        try:
            for command in (configure, compile_):
                subprocess.run(command, check=True, stdout=subprocess.DEVNULL if not self.verbose else None)
        except subprocess.CalledProcessError as exc:
            if required:
                raise
            print(f"nbvh: building the C++ runtime failed ({exc}); the wheel has no native runtime", file=sys.stderr)
            return None
        return (build / RUNTIME_LIBRARY).resolve()


packages, package_dir = _packages()
PACKAGE_DATA = {
    "nbvh.proto": ["nbvh/v1/*.proto", "nbvh/v1/*.pyi"],  # the contracts and the generated modules' type stubs
    "nbvh.server.store": ["migrations/script.py.mako"],  # Alembic's template for new revisions
    "nbvh.server": ["console/dist/**/*"],  # the built web console, when npm run build ran first (docs/console.md)
}
NATIVE = {
    "nbvh.worker.bvh._sah": "worker/bvh/native/sah_builder.cpp",
    "nbvh.worker.engine._hashgrid_cpu": "worker/engine/native/hashgrid_cpu.cpp",
    "nbvh.worker.engine._first_leaf_cpu": "worker/engine/native/first_leaf_cpu.cpp",
    "nbvh.worker.assets._subdivision": "worker/assets/native/subdivision.cpp",
}
# Extensions that link a system library: (libraries, a header that says it is installed). Where the header is
# missing (no libosd-dev on a non-root developer machine) the extension is left out and the build still succeeds;
# the Python side says what that costs (worker/assets/subdivision.py: cages, with a warning).
NATIVE_LIBRARIES = {
    "nbvh.worker.assets._subdivision": (["osdCPU"], "opensubdiv/far/topologyRefiner.h"),  # Debian libosd-dev
}


def _system_header(header: str) -> bool:
    roots = [os.environ.get("OPENSUBDIV_ROOT", ""), sys.prefix, "/usr/local", "/usr"]
    return any(root and (Path(root) / "include" / header).is_file() for root in roots)


def _native_libraries(name: str) -> list[str] | None:
    """The libraries ``name`` links, or None when they are not installed (the extension is then not built)."""
    libraries, header = NATIVE_LIBRARIES.get(name, ([], ""))
    if header and not _system_header(header):
        print(f"nbvh: {header} not found; {name} is not built (install libosd-dev)", file=sys.stderr)
        return None
    return libraries


# Native code shared with the C++ runtime (client/native/common/parallel_for.hpp: the one way of fanning out over
# threads). `depends` rebuilds the extensions when it changes and puts it into the sdist.
NATIVE_INCLUDE = "client/native"
NATIVE_DEPENDS = ["client/native/common/parallel_for.hpp"]
ext_modules = [
    Pybind11Extension(
        name,
        sources=[source],
        include_dirs=[NATIVE_INCLUDE],
        depends=NATIVE_DEPENDS,
        cxx_std=17,
        extra_compile_args=["-O3"],
        libraries=libraries,
    )
    for name, source in NATIVE.items()
    if (ROOT / source).exists() and (libraries := _native_libraries(name)) is not None
]

if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "protos":
        generate_protos()
    else:
        # Data files are listed, not discovered: discovery would take the native source folders (C++ sources
        # beside the extensions, built, not shipped as package data) for packages setuptools was not told of,
        # and warn about each on every install.
        setup(
            packages=packages,
            package_dir=package_dir,
            ext_modules=ext_modules,
            include_package_data=False,
            package_data=PACKAGE_DATA,
            cmdclass={"build_py": BuildPyWithProtos, "build_ext": BuildExtWithRuntime},
        )
