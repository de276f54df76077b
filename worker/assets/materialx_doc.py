"""Reading a MaterialX (.mtlx) document through the ``materialx`` package, confined to the asset root.

The document's bytes are read by us (size-checked, inside the root; members of a .usdz through Ar), never by
MaterialX's own file reader, and every ``xi:include`` goes through the same checks: MaterialX would otherwise
follow an include to any file on the worker. The standard node library is attached (not copied) so that nodes
can be matched to their node definitions (``ND_image_color3`` ...) and their defaults.
"""

from __future__ import annotations

import functools
import os
import posixpath
from typing import Any

import MaterialX as mx
from pxr import Ar

from nbvh.worker.intake import errors
from nbvh.worker.intake.errors import AssetError

from .paths import AssetRoot, package_file
from .usd_files import read_usd_file

MAX_INCLUDES = 64
"""xi:include files one document may pull in (a chain of includes is otherwise unbounded)."""


@functools.lru_cache(maxsize=1)
def standard_library() -> Any:
    """MaterialX's bundled node definitions (stdlib, pbrlib, bxdf ...), loaded once per process (~60 ms)."""
    lib = mx.createDocument()
    mx.loadLibraries(mx.getDefaultDataLibraryFolders(), mx.getDefaultDataSearchPath(), lib)
    return lib


def read_document(identifier: str, root: AssetRoot, *, referrer: str) -> Any:
    """Parse the .mtlx at ``identifier`` (a file path or a package member ``/a/b.usdz[look.mtlx]``).

    Raises ``outside_reference`` for the document or an include outside the root, ``too_large`` for a file over
    ``max_file_bytes``, FileNotFoundError when it does not exist, and ``unreadable`` when it is not MaterialX.
    """
    doc = mx.createDocument()
    reader = _Reader(root)
    reader.parse(doc, identifier, referrer)
    doc.setDataLibrary(standard_library())
    return doc


def anchored(path: str, document: str) -> str:
    """``path`` as named inside ``document`` (a filename, an include href), made absolute: MaterialX paths are
    relative to the document. The "./" keeps Ar from treating a bare name as a search-path lookup, which is
    left unanchored when the file does not exist. Members of a .usdz stay inside it (``/a/p.usdz[tex/b.png]``)."""
    if package_file(document) != document and not os.path.isabs(path):
        # Ar anchors to the package's folder on disk, losing the package: join inside it instead, as USD's own
        # package-relative paths do. A path climbing out of the package's root is read beside the package.
        package, inner = Ar.SplitPackageRelativePathOuter(document)
        joined = posixpath.normpath(posixpath.join(posixpath.dirname(inner), path))
        if not joined.startswith("../"):
            return str(Ar.JoinPackageRelativePath([package, joined]))
        document = package
    if not os.path.isabs(path) and not path.startswith(("./", "../")):
        path = "./" + path
    return str(Ar.GetResolver().CreateIdentifier(path, Ar.ResolvedPath(document)))


class _Reader:
    """Parses one document and its includes, remembering what was read to stop include cycles."""

    def __init__(self, root: AssetRoot):
        self.root = root
        self.seen: set[str] = set()

    def parse(self, doc: Any, identifier: str, referrer: str) -> None:
        self.root.check(identifier, referrer=referrer, what="MaterialX document")
        text = self._read(identifier, referrer)
        options = mx.XmlReadOptions()
        options.readXIncludeFunction = functools.partial(self._include, identifier)
        try:
            mx.readFromXmlString(doc, text, mx.FileSearchPath(), options)
        except AssetError:
            raise
        except Exception as exc:  # MaterialX raises its own parse/semantic exception types
            raise AssetError(
                errors.UNREADABLE, f"{identifier}: cannot read MaterialX document: {exc}", source=identifier
            ) from exc

    def _include(self, including: str, doc: Any, filename: Any, _search: Any, _options: Any) -> None:
        """MaterialX's include callback: ``filename`` is the href, relative to the including document."""
        href = filename.asString() if hasattr(filename, "asString") else str(filename)
        target = anchored(href, including)
        if target in self.seen:
            return  # a cycle, or a file included twice: its elements are already there
        if len(self.seen) > MAX_INCLUDES:
            raise AssetError(
                errors.TOO_LARGE,
                f"{including}: more than {MAX_INCLUDES} MaterialX includes",
                source=including,
            )
        self.parse(doc, target, f"{including} (xi:include)")

    def _read(self, identifier: str, referrer: str) -> str:
        self.seen.add(identifier)
        data = read_usd_file(self.root, identifier, label=identifier, referrer=referrer, what="MaterialX document")
        return data.decode("utf-8", errors="replace")
