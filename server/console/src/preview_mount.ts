// Where the in-page bundle preview (src/preview/, built separately) plugs into the report page. The preview is
// optional at build time: import.meta.glob finds src/preview/index.ts when it exists and nothing otherwise, so
// the console builds, and the report page simply has no Preview section, without it. The contract:
//
//   export function renderPreview(canvas: HTMLCanvasElement, bundle: Uint8Array, camera?: unknown,
//                                 signal?: AbortSignal): Promise<unknown> | unknown
//
// called with the job's bundle bytes (fetched with the token) and no camera (the preview's own default orbit
// camera); the module is loaded only when the user asks for the preview. See docs/console.md.

import { api, type Job } from "./api";
import { h } from "./dom";
import { errorBox } from "./ui";

export interface PreviewModule {
  renderPreview(canvas: HTMLCanvasElement, bundle: Uint8Array, camera?: unknown, signal?: AbortSignal): Promise<unknown> | unknown;
}

const modules = import.meta.glob<PreviewModule>("./preview/index.ts");

/** The report page's Preview section, or null when the console was built without src/preview/. */
export function previewSection(id: string, job: Job): HTMLElement | null {
  const load = modules["./preview/index.ts"];
  if (!load || job.bundle?.scene_package) return null;
  const canvas = h("canvas", { id: "preview-canvas", width: 320, height: 240, "aria-label": "Neural render of the bundle, in this page" });
  const status = h("div", { "aria-live": "polite" });
  const start = h("button", { type: "button", id: "preview-start" }, "Render the bundle in this page");
  const controller = new AbortController();
  start.addEventListener("click", async () => {
    start.disabled = true;
    status.replaceChildren("Loading the bundle and the WebAssembly runtime…");
    try {
      const [mod, blob] = await Promise.all([load(), api.blob(`/v1/jobs/${id}/bundle`)]);
      await mod.renderPreview(canvas, new Uint8Array(await blob.arrayBuffer()), undefined, controller.signal);
      status.replaceChildren("Rendered in this page with onnxruntime-web.");
      start.hidden = true; // the preview's own controls take over from here
    } catch (exc) {
      status.replaceChildren(errorBox(exc, "The preview failed"));
      start.disabled = false;
    }
  });
  window.addEventListener("hashchange", () => controller.abort(), { once: true });
  return h(
    "section",
    { "aria-labelledby": "preview-title", id: "preview-mount" },
    h("h2", { id: "preview-title" }, "Preview in the page"),
    start,
    canvas,
    status,
  );
}
