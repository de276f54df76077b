"""Opening a USD stage without reading anything outside the asset root.

Composition follows sublayers, references and payloads wherever they point, so the layer graph is walked first
with Sdf (one layer at a time, each dependency confined *before* it is opened); only then is the stage composed.
Afterwards every layer the stage actually used is checked again, which also covers anything the pre-walk could
not predict (resolver search paths, expression-valued asset paths).
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from pathlib import Path

from pxr import Sdf, Tf, Usd

from nbvh.proto.variants import VariantChoice
from nbvh.worker.intake import errors
from nbvh.worker.intake.errors import AssetError

from .limits import ImportLimits
from .materialx_layer import is_materialx, substitute_materialx
from .paths import ENTRY, AssetRoot, check_file_size, package_file
from .report import WarningLog
from .usd_variants import select_variants


def open_stage(
    path: Path, root: AssetRoot, limits: ImportLimits, log: WarningLog, variants: Sequence[VariantChoice] = ()
) -> Usd.Stage:
    """Confine the layer graph, then open the stage with every payload loaded and ``variants`` selected."""
    source = str(path)
    # Holding the layers keeps them in Sdf's registry, so composition reuses them instead of parsing again.
    layers = confine_layer_graph(source, root, limits, log)
    try:
        stage = Usd.Stage.Open(source, Usd.Stage.LoadAll)
    except Tf.ErrorException as exc:
        raise AssetError(
            errors.UNREADABLE, f"{source}: cannot open USD stage: {tf_message(exc)}", source=source
        ) from exc
    if stage is None:
        raise AssetError(errors.UNREADABLE, f"{source}: cannot open USD stage", source=source)
    select_variants(stage, variants, source)  # before the check below: a selection can bring in layers of its own
    for layer in stage.GetUsedLayers():
        if layer.anonymous:  # the session layer, in memory only
            continue
        root.check(layer.realPath or layer.identifier, referrer=source, what="USD layer")
    for err in stage.GetCompositionErrors():
        log.warn(f"{source}: USD composition: {err}")
    del layers
    return stage


def confine_layer_graph(
    entry: str, root: AssetRoot, limits: ImportLimits, log: WarningLog | None = None
) -> list[Sdf.Layer]:
    """Open the entry layer and, transitively, every sublayer/reference/payload it names (all variants
    included), raising ``outside_reference`` for the first one outside the root and ``unreadable`` for one that
    exists but cannot be parsed. Dependencies that do not exist are left to composition, which reports them.
    A MaterialX document is replaced, in the referencing layer, by an in-memory layer (materialx_layer.py).
    Returns the opened layers."""
    pending: list[tuple[str, str]] = [(entry, ENTRY)]
    seen: set[str] = set()
    opened: list[Sdf.Layer] = []
    mtlx_layers: dict[str, Sdf.Layer] = {}
    while pending:
        identifier, referrer = pending.pop()
        if identifier in seen:
            continue
        seen.add(identifier)
        root.check(identifier, referrer=referrer, what="USD layer")
        outer = package_file(identifier)
        if not os.path.isfile(outer):
            continue
        if outer == identifier:
            check_file_size(outer, limits)
        try:
            layer = Sdf.Layer.FindOrOpen(identifier)
        except Tf.ErrorException as exc:
            via = "" if referrer == ENTRY else f" (referenced by {referrer})"
            raise AssetError(
                errors.UNREADABLE, f"{identifier}: cannot read USD layer{via}: {tf_message(exc)}", source=identifier
            ) from exc
        if layer is None:
            raise AssetError(
                errors.UNREADABLE,
                f"{identifier}: cannot read USD layer (referenced by {referrer})",
                source=identifier,
                where=referrer,
            )
        opened.append(layer)
        for dep in layer.GetCompositionAssetDependencies():
            if not dep or dep.startswith("`"):  # expression-valued: only composition can evaluate it
                continue
            resolved = layer.ComputeAbsolutePath(dep)
            if not os.path.isabs(package_file(resolved)) and layer.realPath:
                # A search-path style name (no "./") that the resolver could not find stays relative; anchor it
                # to the referencing layer, as a relative reference is, never to the worker's working folder.
                resolved = os.path.join(os.path.dirname(layer.realPath), resolved)
            if is_materialx(resolved):  # usd-core has no usdMtlx file format: composition cannot open it
                opened.append(substitute_materialx(layer, dep, resolved, root, log, mtlx_layers))
                continue
            pending.append((resolved, layer.identifier))
    return opened


_TF_ERROR = re.compile(r"Error in '[^']*' at line \d+ in file [^:]* : '(.*?)'\s*(?=Error in|$)", re.DOTALL)


def tf_message(exc: Exception) -> str:
    """The human part of a pxr error ("Error in 'Func' at line N in file F : 'message'"), without C++ noise."""
    try:
        text = str(exc).strip()
    except UnicodeDecodeError:
        # pxr quotes the offending bytes of the layer in its message and then fails to decode its own text as
        # UTF-8 (found by fuzzing): say what is wrong instead of raising from the error path.
        return "its text is not valid UTF-8 where the USD parser stopped (damaged or not a .usda file)"
    messages = [m.strip() for m in _TF_ERROR.findall(text)] or [text]
    joined = "; ".join(m.replace("pxrInternal_v0_", "").strip() for m in messages if m)
    joined = re.sub(r"\d+_\d+__pxrReserved__::", "", joined)
    return joined[:500] or type(exc).__name__
