// Rendering a camera view of a bundle: one closest-hit query per pixel through the traversal of traversal.ts,
// and a progressive renderer that paints a canvas coarse-to-fine (every 8th pixel first, then 4th, 2nd, all), so a
// moving camera gets a blocky image at once and a sharp one when it stops.

import type { Bundle } from "./bundle";
import { pixelDirection, type CameraView } from "./camera";
import { CutTree, traceRays, type ChordEvaluator, type Ray } from "./traversal";

/** What a rendered pixel holds. ``depth`` is the ray parameter of a unit direction: the distance from the eye. */
export interface Frame {
  width: number;
  height: number;
  /** 1 where the ray hit, 0 where it missed. */
  hit: Uint8Array;
  /** Distance to the hit, +inf on a miss. */
  depth: Float32Array;
  /** (width * height x 3) unit shading normals, zero on a miss. */
  normal: Float32Array;
  /** (width * height x 3) linear albedo. */
  albedo: Float32Array;
  /** (width * height x 3) the unit ray directions (for shading). */
  direction: Float32Array;
  /** 1 where the pixel has been traced. */
  traced: Uint8Array;
}

export function emptyFrame(width: number, height: number): Frame {
  const n = width * height;
  return {
    width,
    height,
    hit: new Uint8Array(n),
    depth: new Float32Array(n).fill(Infinity),
    normal: new Float32Array(3 * n),
    albedo: new Float32Array(3 * n),
    direction: new Float32Array(3 * n),
    traced: new Uint8Array(n),
  };
}

/** A bundle opened for rendering: its cut tree, model header and network. */
export interface Scene {
  bundle: Bundle;
  tree: CutTree;
  evaluate: ChordEvaluator;
}

/** Trace the pixels ``pixels`` (indices j * width + i) of ``view`` into ``frame``; false when abandoned. */
export async function tracePixels(
  scene: Scene,
  view: CameraView,
  frame: Frame,
  pixels: number[],
  lod: number,
  keepGoing?: () => boolean,
): Promise<boolean> {
  const rays: Ray[] = pixels.map((p) => {
    const direction = pixelDirection(view, frame.width, frame.height, p % frame.width, Math.floor(p / frame.width));
    // Rays are float32 on their way into every runtime; round here so all of them see the same rays.
    return {
      origin: [Math.fround(view.eye[0]), Math.fround(view.eye[1]), Math.fround(view.eye[2])],
      direction: [Math.fround(direction[0]), Math.fround(direction[1]), Math.fround(direction[2])],
      tmin: 0,
      tmax: Infinity,
      lod,
    };
  });
  const hits = await traceRays(scene.tree, scene.bundle.model, rays, scene.evaluate, { keepGoing });
  if (hits === null) return false;
  hits.forEach((h, k) => {
    const p = pixels[k];
    frame.traced[p] = 1;
    frame.hit[p] = h.hit ? 1 : 0;
    frame.depth[p] = h.t;
    frame.normal.set(h.normal, 3 * p);
    frame.albedo.set(h.albedo, 3 * p);
    frame.direction.set(rays[k].direction, 3 * p);
  });
  return true;
}

/** Render every pixel of ``view`` at once (the agreement test's entry point). */
export async function renderView(
  scene: Scene,
  view: CameraView,
  width: number,
  height: number,
  lod: number,
): Promise<Frame> {
  const frame = emptyFrame(width, height);
  await tracePixels(scene, view, frame, [...Array(width * height).keys()], lod);
  return frame;
}

export type ShadingMode = "shaded" | "normal" | "depth" | "mask";

function srgb(linear: number): number {
  const c = Math.min(1, Math.max(0, linear));
  return Math.round(255 * (c <= 0.0031308 ? 12.92 * c : 1.055 * c ** (1 / 2.4) - 0.055));
}

/** Paint ``frame`` into RGBA pixels; an untraced pixel shows the traced one whose block (of ``stride``) holds it. */
export function shade(frame: Frame, mode: ShadingMode, stride: number, rgba: Uint8ClampedArray): void {
  const { width, height } = frame;
  let near = Infinity;
  let far = -Infinity;
  for (let p = 0; p < width * height; p++) {
    if (frame.traced[p] && frame.hit[p]) {
      near = Math.min(near, frame.depth[p]);
      far = Math.max(far, frame.depth[p]);
    }
  }
  for (let j = 0; j < height; j++) {
    for (let i = 0; i < width; i++) {
      let p = j * width + i;
      if (!frame.traced[p]) p = (j - (j % stride)) * width + (i - (i % stride));
      const o = 4 * (j * width + i);
      let rgb: [number, number, number] = [24, 26, 30]; // background: a miss
      if (frame.hit[p]) {
        const n = [frame.normal[3 * p], frame.normal[3 * p + 1], frame.normal[3 * p + 2]];
        if (mode === "mask") rgb = [255, 255, 255];
        else if (mode === "normal") rgb = [0, 1, 2].map((k) => Math.round(127.5 * (n[k] + 1))) as typeof rgb;
        else if (mode === "depth") {
          const f = far > near ? (frame.depth[p] - near) / (far - near) : 0;
          const v = Math.round(255 * (1 - 0.8 * f));
          rgb = [v, v, v];
        } else {
          // A headlight: the normal is the asset's own, not flipped towards the ray (§8.5), hence |n . d|.
          const d = [frame.direction[3 * p], frame.direction[3 * p + 1], frame.direction[3 * p + 2]];
          const lambert = Math.abs(n[0] * d[0] + n[1] * d[1] + n[2] * d[2]);
          const light = 0.15 + 0.85 * lambert;
          rgb = [0, 1, 2].map((k) => srgb(frame.albedo[3 * p + k] * light)) as typeof rgb;
        }
      }
      rgba[o] = rgb[0];
      rgba[o + 1] = rgb[1];
      rgba[o + 2] = rgb[2];
      rgba[o + 3] = 255;
    }
  }
}

/** Pixels first traced at ``stride``: on its grid but not on the grid of the previous (twice as coarse) pass. */
export function passPixels(width: number, height: number, stride: number, coarsest: number): number[] {
  const out: number[] = [];
  for (let j = 0; j < height; j += stride) {
    for (let i = 0; i < width; i += stride) {
      const seen = stride < coarsest && i % (2 * stride) === 0 && j % (2 * stride) === 0;
      if (!seen) out.push(j * width + i);
    }
  }
  return out;
}

export interface ProgressInfo {
  /** Passes finished (1..passes). */
  pass: number;
  passes: number;
  /** Seconds since this view's first pass began. */
  seconds: number;
  /** Pixels traced so far and in all. */
  traced: number;
  pixels: number;
}

/** Paints views of a scene into a canvas, coarse to fine; a new view abandons the one in progress. */
export class ProgressiveRenderer {
  private generation = 0;
  private frame: Frame;
  private readonly context: CanvasRenderingContext2D;
  private stride = 1;
  mode: ShadingMode = "shaded";
  lod: number;
  /** Coarsest pass stride (a power of two). */
  coarsest = 8;
  onProgress: (info: ProgressInfo) => void = () => {};
  /** The render started last (true when it finished, false when a newer view replaced it). */
  latest: Promise<boolean> = Promise.resolve(true);

  constructor(
    private readonly scene: Scene,
    private readonly canvas: HTMLCanvasElement,
  ) {
    const context = canvas.getContext("2d");
    if (!context) throw new Error("this browser gives no 2D canvas context");
    this.context = context;
    this.frame = emptyFrame(canvas.width, canvas.height);
    this.lod = scene.bundle.model.lodCount - 1;
  }

  /** The frame of the view last rendered (complete when the last pass has finished). */
  get current(): Frame {
    return this.frame;
  }

  /** Start rendering ``view``; resolves true when every pass finished, false when a newer view replaced it. */
  render(view: CameraView): Promise<boolean> {
    this.latest = this.renderPasses(view);
    return this.latest;
  }

  /** Resolves when the renderer has nothing left to do: the latest view fully rendered. */
  async settled(): Promise<void> {
    let waited: Promise<boolean>;
    do {
      waited = this.latest;
      await waited;
    } while (waited !== this.latest);
  }

  private async renderPasses(view: CameraView): Promise<boolean> {
    const generation = ++this.generation;
    const stillCurrent = () => generation === this.generation;
    const { width, height } = this.canvas;
    const frame = emptyFrame(width, height);
    const started = performance.now();
    const strides: number[] = [];
    for (let s = this.coarsest; s >= 1; s /= 2) strides.push(s);
    let traced = 0;
    for (const [k, stride] of strides.entries()) {
      const pixels = passPixels(width, height, stride, this.coarsest);
      if (!(await tracePixels(this.scene, view, frame, pixels, this.lod, stillCurrent)) || !stillCurrent()) {
        return false;
      }
      traced += pixels.length;
      this.frame = frame;
      this.stride = stride;
      this.repaint();
      this.onProgress({
        pass: k + 1,
        passes: strides.length,
        seconds: (performance.now() - started) / 1000,
        traced,
        pixels: width * height,
      });
      await new Promise((resolve) => setTimeout(resolve, 0)); // let input events in between passes
    }
    return true;
  }

  /** Paint the current frame again (after a change of shading mode). */
  repaint(): void {
    const image = this.context.createImageData(this.frame.width, this.frame.height);
    shade(this.frame, this.mode, this.stride, image.data);
    this.context.putImageData(image, 0, 0);
  }
}
