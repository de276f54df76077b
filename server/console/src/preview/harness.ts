// The preview's standalone page (harness.html?bundle=URL): mounts the preview and exposes window.nbvhPreview, the
// functions the agreement tests (tests/server/console/test_preview*.py) call through Playwright.

import { BundleError, decodeBundle, networkTensorCount, tensorNames, type Bundle } from "./bundle";
import { pixelDirection, type CameraView } from "./camera";
import { mountPreview, renderPreview, type PreviewHandle } from "./index";
import { renderView } from "./renderer";
import { RayTraversal, traceRays, type Ray } from "./traversal";

function fromBase64(text: string): Uint8Array {
  const binary = atob(text);
  const bytes = new Uint8Array(binary.length);
  for (let i = 0; i < binary.length; i++) bytes[i] = binary.charCodeAt(i);
  return bytes;
}

/** The camera's rays, float32 as every runtime receives them. */
function cameraRays(view: CameraView, width: number, height: number, lod: number): Ray[] {
  const rays: Ray[] = [];
  const eye = view.eye.map(Math.fround) as Ray["origin"];
  for (let j = 0; j < height; j++) {
    for (let i = 0; i < width; i++) {
      const d = pixelDirection(view, width, height, i, j).map(Math.fround) as Ray["direction"];
      rays.push({ origin: eye, direction: d, tmin: 0, tmax: Infinity, lod });
    }
  }
  return rays;
}

/** What the reader decoded, for comparison with the reference reader. */
function summary(bundle: Bundle) {
  const m = bundle.model;
  const names = tensorNames(m);
  return {
    formatMajor: bundle.formatMajor,
    formatMinor: bundle.formatMinor,
    fileSize: bundle.fileSize,
    sections: Object.fromEntries([...bundle.sections].map(([tag, s]) => [tag, s.size])),
    manifest: bundle.manifest,
    model: { ...m },
    nodes: {
      count: bundle.nodes.count,
      bmin: [...bundle.nodes.bmin],
      bmax: [...bundle.nodes.bmax],
      child: [...bundle.nodes.child],
      lod: [...bundle.nodes.lod],
    },
    tensors: m.tensors.map((t, i) => {
      // Network tensors as float32 values with their scales applied; the scale tensors as stored.
      const values = i < networkTensorCount(m) ? bundle.dequantized(i) : (bundle.tensor(i) as Float32Array);
      let sum = 0;
      let sumAbs = 0;
      for (const v of values) {
        sum += v;
        sumAbs += Math.abs(v);
      }
      return { name: names[i], rows: t.rows, cols: t.cols, dtype: t.dtype, sum, sumAbs, first: [...values.slice(0, 8)] };
    }),
  };
}

let preview: PreviewHandle | null = null;

async function start(): Promise<PreviewHandle> {
  const url = new URLSearchParams(location.search).get("bundle");
  if (!url) throw new Error("name the bundle: harness.html?bundle=URL");
  const response = await fetch(url);
  if (!response.ok) throw new Error(`GET ${url}: ${response.status}`);
  const host = document.getElementById("preview")!;
  preview = await mountPreview(host, await response.arrayBuffer());
  return preview;
}

const ready = start();

const api = {
  /** Resolves when the bundle is decoded and its network loaded; rejects with the reason otherwise. */
  ready: ready.then(() => true),
  inspect: async () => summary((await ready).scene.bundle),
  /** The BundleError code the reader gives ``base64`` bytes, or null when it accepts them. */
  decodeError: (base64: string): string | null => {
    try {
      decodeBundle(fromBase64(base64));
      return null;
    } catch (exc) {
      if (exc instanceof BundleError) return exc.code;
      throw exc;
    }
  },
  /** Per ray (flat x, y, z lists, float32 values): the first leaf the traversal reaches and its chord [ta, tb]
   *  (leaf -1 where there is none). */
  firstLeaves: async (origins: number[], directions: number[], lod: number) => {
    const { scene } = await ready;
    const leaf: number[] = [];
    const ta: number[] = [];
    const tb: number[] = [];
    for (let r = 0; 3 * r < origins.length; r++) {
      const ray: Ray = {
        origin: [origins[3 * r], origins[3 * r + 1], origins[3 * r + 2]],
        direction: [directions[3 * r], directions[3 * r + 1], directions[3 * r + 2]],
        tmin: 0,
        tmax: Infinity,
        lod,
      };
      const traversal = new RayTraversal(scene.tree, scene.bundle.model, ray);
      const first = traversal.nextLeaf();
      const chord = first >= 0 ? traversal.chord(first) : null;
      leaf.push(first);
      ta.push(chord ? chord.ta : NaN);
      tb.push(chord ? chord.tb : NaN);
    }
    return { leaf, ta, tb };
  },
  /** Closest-hit (or any-hit) queries of arbitrary rays: flat x, y, z lists and per-ray interval and LoD. */
  query: async (
    origins: number[],
    directions: number[],
    tmin: number[],
    tmax: number[],
    lod: number[],
    anyHit: boolean,
  ) => {
    const { scene } = await ready;
    const rays: Ray[] = tmin.map((_, r) => ({
      origin: [origins[3 * r], origins[3 * r + 1], origins[3 * r + 2]],
      direction: [directions[3 * r], directions[3 * r + 1], directions[3 * r + 2]],
      tmin: tmin[r],
      tmax: tmax[r],
      lod: lod[r],
    }));
    const hits = (await traceRays(scene.tree, scene.bundle.model, rays, scene.evaluate, { anyHit }))!;
    return {
      hit: hits.map((h) => h.hit),
      t: hits.map((h) => (Number.isFinite(h.t) ? Math.fround(h.t) : null)),
      normal: hits.flatMap((h) => h.normal),
      albedo: hits.flatMap((h) => h.albedo),
    };
  },
  /** Raw network answers for chords (flat float32 x, y, z lists). */
  segments: async (entry: number[], exit: number[]) => {
    const { scene } = await ready;
    const out = await scene.evaluate(new Float32Array(entry), new Float32Array(exit), entry.length / 3);
    return {
      visibility: [...out.visibility],
      depth: [...out.depth],
      normal: [...out.normal],
      albedo: [...out.albedo],
    };
  },
  /** Render ``view`` at width x height in one go: hit mask, depth (+inf as null), the rays, and the time taken. */
  render: async (view: CameraView, width: number, height: number, lod: number) => {
    const { scene } = await ready;
    const started = performance.now();
    const frame = await renderView(scene, view, width, height, lod);
    const seconds = (performance.now() - started) / 1000;
    const rays = cameraRays(view, width, height, lod);
    return {
      seconds,
      hit: [...frame.hit],
      depth: [...frame.depth].map((d) => (Number.isFinite(d) ? d : null)),
      normal: [...frame.normal],
      directions: rays.flatMap((r) => r.direction),
      eye: rays[0].origin,
    };
  },
  /** The orbit camera's state and the canvas's frame once the latest view is fully rendered (after input). */
  settled: async () => {
    const { camera, renderer } = await ready;
    await renderer.settled();
    const frame = renderer.current;
    return {
      yaw: camera.yaw,
      pitch: camera.pitch,
      distance: camera.distance,
      target: camera.target,
      hits: frame.hit.reduce((sum, h) => sum + h, 0),
      traced: frame.traced.reduce((sum, t) => sum + t, 0),
      pixels: frame.width * frame.height,
      status: document.querySelector(".preview-status")?.textContent ?? "",
    };
  },
  /** The console's entry point on a canvas of its own: render the harness's bundle with a fixed ``view``, then end it
   *  through the abort signal; reports what was shown and what was left behind. */
  consoleContract: async (view: CameraView | undefined, width: number, height: number) => {
    const url = new URLSearchParams(location.search).get("bundle")!;
    const bytes = new Uint8Array(await (await fetch(url)).arrayBuffer());
    const canvas = document.createElement("canvas");
    canvas.width = width;
    canvas.height = height;
    const section = document.createElement("section");
    section.append(canvas);
    document.body.append(section);
    const controller = new AbortController();
    const handle = await renderPreview(canvas, bytes, view, controller.signal);
    const frame = handle.renderer.current;
    const shown = {
      hits: frame.hit.reduce((sum, h) => sum + h, 0),
      traced: frame.traced.reduce((sum, t) => sum + t, 0),
      controlsAfterCanvas: canvas.nextElementSibling === handle.controls,
      focusable: canvas.tabIndex === 0,
    };
    controller.abort();
    const left = section.children.length;
    section.remove();
    return { ...shown, elementsAfterAbort: left };
  },
  /** The progressive renderer's state: the frame shown in the canvas, after its last pass. */
  progressive: async () => {
    const handle = await ready;
    const done = await handle.refresh();
    return { done, hit: [...handle.renderer.current.hit], traced: [...handle.renderer.current.traced] };
  },
};

declare global {
  interface Window {
    nbvhPreview: typeof api;
  }
}

window.nbvhPreview = api;
