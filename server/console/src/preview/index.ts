// The bundle preview: a bundle's bytes in, an orbit-camera view of the neural asset out, rendered in the page by
// the bundle's own ONNX graph (onnxruntime-web) and the traversal of docs/bundle-format.md §8 (traversal.ts).
//
//   renderPreview(canvas, bytes, undefined, signal)   the console's report page (src/preview_mount.ts)
//   mountPreview(element, bytes)                      a canvas with its controls inside element (harness.html)

import { BundleError, decodeBundle, DTYPE_INT8 } from "./bundle";
import { OrbitCamera, type CameraView, type UpAxis } from "./camera";
import { attachOrbitControls, KEY_HELP } from "./controls";
import { ChordNetwork } from "./network";
import { ProgressiveRenderer, type ProgressInfo, type Scene, type ShadingMode } from "./renderer";
import { CutTree } from "./traversal";

export { BundleError, decodeBundle } from "./bundle";
export type { CameraView } from "./camera";
export { renderView } from "./renderer";

/** A scene whose network is an onnxruntime-web session (released by the preview's destroy()). */
export type NetworkScene = Scene & { network: ChordNetwork };

/** Decode and validate ``bytes`` and load the bundle's graph into onnxruntime-web. */
export async function openScene(bytes: Uint8Array): Promise<NetworkScene> {
  const bundle = decodeBundle(bytes);
  const network = await ChordNetwork.create(bundle);
  return {
    bundle,
    tree: new CutTree(bundle.nodes),
    network,
    evaluate: (entry, exit, count) => network.evaluate(entry, exit, count),
  };
}

export interface PreviewHandle {
  scene: NetworkScene;
  camera: OrbitCamera;
  renderer: ProgressiveRenderer;
  /** The shading and LoD choice, the model's facts and the key help (for the page to place near the canvas). */
  controls: HTMLElement;
  /** The progress line (role=status). */
  status: HTMLElement;
  /** Render the camera's current view again (after changing ``camera`` from code). */
  refresh(): Promise<boolean>;
  /** Detach the controls, remove the preview's elements and release the network. */
  destroy(): void;
}

function el<K extends keyof HTMLElementTagNameMap>(
  tag: K,
  attrs: Record<string, string> = {},
  ...children: Array<Node | string>
): HTMLElementTagNameMap[K] {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs)) node.setAttribute(key, value);
  node.append(...children);
  return node;
}

let instances = 0;

function upAxisOf(manifest: Record<string, unknown>): UpAxis {
  const source = manifest.source as Record<string, unknown> | undefined;
  return String(source?.up_axis ?? "Y").toUpperCase() === "Z" ? "Z" : "Y";
}

function describe(info: ProgressInfo): string {
  const done = info.pass === info.passes ? "Done" : `Pass ${info.pass} of ${info.passes}`;
  const px = (n: number) => n.toLocaleString("en");
  return `${done}: ${px(info.traced)} of ${px(info.pixels)} pixels in ${info.seconds.toFixed(1)} s.`;
}

function facts(scene: Scene): string {
  const { bundle } = scene;
  const m = bundle.model;
  const precision = (dtype: number) => (dtype === DTYPE_INT8 ? "int8" : "fp16");
  return (
    `Format ${bundle.formatMajor}.${bundle.formatMinor}; ${m.nodeCount.toLocaleString("en")} nodes, ` +
    `${m.lodCount} level${m.lodCount > 1 ? "s" : ""} of detail; hash grid of ${m.levels} levels ` +
    `(${precision(m.gridDtype)}); MLP ${m.mlpHiddenLayers} x ${m.mlpWidth} (${precision(m.mlpDtype)})` +
    `${m.pointNormalLayers ? "; point normals" : ""}.`
  );
}

/** Drive ``canvas`` with an orbit camera over ``scene``: controls, progressive rendering, status. The canvas keeps
 *  its width and height attributes as the rendering resolution; CSS scales it up, pixelated. */
export function startPreview(canvas: HTMLCanvasElement, scene: NetworkScene, view?: CameraView): PreviewHandle {
  const id = `nbvh-preview-${++instances}`;
  canvas.tabIndex = 0;
  canvas.setAttribute("role", "img");
  canvas.setAttribute(
    "aria-label",
    "Neural render of the bundle in this page. Drag or use the arrow keys to orbit, the wheel or + and - to zoom.",
  );
  canvas.style.imageRendering = "pixelated";
  canvas.style.touchAction = "none";

  const [boxMin, boxMax] = scene.tree.rootBox();
  const camera = new OrbitCamera(boxMin, boxMax, upAxisOf(scene.bundle.manifest));
  const renderer = new ProgressiveRenderer(scene, canvas);
  const status = el("p", { class: "preview-status", role: "status", "aria-live": "polite" });
  renderer.onProgress = (info) => {
    status.textContent = describe(info);
  };
  // A fixed view (given by the caller) until the user moves the camera.
  let fixed = view;
  const refresh = () => renderer.render(fixed ?? camera.view());

  const modes: Array<[ShadingMode, string]> = [
    ["shaded", "Shaded (albedo, headlight)"],
    ["normal", "Normals as colours"],
    ["depth", "Depth (near is light)"],
    ["mask", "Hit mask"],
  ];
  const modeSelect = el("select", { id: `${id}-mode` });
  for (const [value, label] of modes) modeSelect.append(el("option", { value }, label));
  modeSelect.addEventListener("change", () => {
    renderer.mode = modeSelect.value as ShadingMode;
    renderer.repaint();
  });
  const lodSelect = el("select", { id: `${id}-lod` });
  const finest = scene.bundle.model.lodCount - 1;
  for (let lod = finest; lod >= 0; lod--) {
    lodSelect.append(el("option", { value: String(lod) }, lod === finest ? `${lod} (finest)` : String(lod)));
  }
  lodSelect.disabled = finest === 0;
  lodSelect.addEventListener("change", () => {
    renderer.lod = Number(lodSelect.value);
    void refresh();
  });
  const keys = el("dl", { class: "preview-keys" });
  keys.append(el("dt", {}, "Drag"), el("dd", {}, "orbit (right or Shift + drag: pan)"));
  keys.append(el("dt", {}, "Wheel"), el("dd", {}, "zoom"));
  for (const [key, action] of KEY_HELP) keys.append(el("dt", {}, key), el("dd", {}, action));
  const controls = el(
    "div",
    { class: "preview-controls" },
    el("label", { for: `${id}-mode` }, "Show "),
    modeSelect,
    " ",
    el("label", { for: `${id}-lod` }, "Level of detail "),
    lodSelect,
    el("p", {}, facts(scene)),
    keys,
    status,
  );

  const detach = attachOrbitControls(canvas, camera, () => {
    fixed = undefined;
    void refresh();
  });
  return {
    scene,
    camera,
    renderer,
    controls,
    status,
    refresh,
    destroy() {
      detach();
      controls.remove();
      void scene.network.release();
    },
  };
}

/** The console's entry point (src/preview_mount.ts): render ``bundle`` into ``canvas`` with the orbit camera (or
 *  the fixed ``camera`` view until the user moves), the controls placed after the canvas; ``signal`` ends it.
 *  Resolves when the first view is fully rendered. */
export async function renderPreview(
  canvas: HTMLCanvasElement,
  bundle: Uint8Array,
  camera?: unknown,
  signal?: AbortSignal,
): Promise<PreviewHandle> {
  const scene = await openScene(bundle);
  const handle = startPreview(canvas, scene, camera as CameraView | undefined);
  canvas.after(handle.controls);
  signal?.addEventListener("abort", () => handle.destroy(), { once: true });
  await handle.refresh();
  return handle;
}

/** A canvas of ``width`` x ``height`` pixels and its controls, inside ``container``. */
export async function mountPreview(
  container: HTMLElement,
  data: ArrayBuffer | Uint8Array,
  width = 192,
  height = 144,
): Promise<PreviewHandle> {
  const loading = el("p", { role: "status" }, "Loading the bundle and the WebAssembly runtime…");
  container.append(loading);
  let scene: NetworkScene;
  try {
    scene = await openScene(data instanceof Uint8Array ? data : new Uint8Array(data));
  } catch (exc) {
    const why = exc instanceof BundleError ? `the bundle is refused (${exc.code}): ${exc.message}` : String(exc);
    loading.textContent = `No preview: ${why}`;
    throw exc;
  }
  loading.remove();
  const canvas = el("canvas", { width: String(width), height: String(height), class: "preview-canvas" });
  canvas.style.width = "100%";
  canvas.style.maxWidth = `${4 * width}px`;
  canvas.style.aspectRatio = `${width} / ${height}`;
  const handle = startPreview(canvas, scene);
  const figure = el("figure", { class: "preview" }, canvas, handle.controls);
  container.append(figure);
  void handle.refresh();
  const destroy = handle.destroy;
  handle.destroy = () => {
    destroy();
    figure.remove();
  };
  return handle;
}
