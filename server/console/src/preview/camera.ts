// A pinhole camera and the orbit camera that drives it. The ray of pixel (i, j) is written out in
// docs/console-preview.md so another implementation (the agreement test's Python) builds the very same rays.

import type { Vec3 } from "./bundle";

/** A pinhole camera: rays from ``eye`` through a ``fovYDegrees`` vertical field of view centred on ``target``. */
export interface CameraView {
  eye: Vec3;
  target: Vec3;
  up: Vec3;
  fovYDegrees: number;
}

export function sub(a: Vec3, b: Vec3): Vec3 {
  return [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
}

export function cross(a: Vec3, b: Vec3): Vec3 {
  return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
}

export function normalize(a: Vec3): Vec3 {
  const n = Math.hypot(a[0], a[1], a[2]);
  return [a[0] / n, a[1] / n, a[2] / n];
}

/** The camera's orthonormal frame: forward, right, up. */
export function cameraFrame(view: CameraView): [Vec3, Vec3, Vec3] {
  const forward = normalize(sub(view.target, view.eye));
  const right = normalize(cross(forward, view.up));
  return [forward, right, cross(right, forward)];
}

/** Unit direction of the ray through the centre of pixel (i, j) of a width x height image, row 0 at the top. */
export function pixelDirection(view: CameraView, width: number, height: number, i: number, j: number): Vec3 {
  const [forward, right, up] = cameraFrame(view);
  const halfHeight = Math.tan((view.fovYDegrees * Math.PI) / 360);
  const x = (((i + 0.5) / width) * 2 - 1) * halfHeight * (width / height);
  const y = (1 - ((j + 0.5) / height) * 2) * halfHeight;
  return normalize([
    forward[0] + x * right[0] + y * up[0],
    forward[1] + x * right[1] + y * up[1],
    forward[2] + x * right[2] + y * up[2],
  ]);
}

/** Which world axis points up: Y (glTF, most scans) or Z (CAD, USD with upAxis Z). */
export type UpAxis = "Y" | "Z";

/** An orbit camera: ``yaw`` about the up axis and ``pitch`` above the horizon, ``distance`` from ``target``. */
export class OrbitCamera {
  target: Vec3;
  distance: number;
  /** Radians about the up axis (see eye()). */
  yaw = 0.6;
  /** Radians, within (-pi/2, pi/2). */
  pitch = 0.35;
  fovYDegrees = 40;
  private readonly home: { target: Vec3; distance: number; yaw: number; pitch: number };

  constructor(
    private readonly boxMin: Vec3,
    private readonly boxMax: Vec3,
    readonly upAxis: UpAxis = "Y",
  ) {
    this.target = [0, 0, 0];
    this.distance = 1;
    this.frame();
    this.home = { target: [...this.target], distance: this.distance, yaw: this.yaw, pitch: this.pitch };
  }

  /** Centre the box and back off until its bounding sphere fills the vertical field of view. */
  private frame(): void {
    const [lo, hi] = [this.boxMin, this.boxMax];
    this.target = [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2];
    const radius = Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) / 2;
    this.distance = (radius / Math.sin((this.fovYDegrees * Math.PI) / 360)) * 1.05;
  }

  get radius(): number {
    const [lo, hi] = [this.boxMin, this.boxMax];
    return Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) / 2;
  }

  reset(): void {
    this.target = [...this.home.target];
    this.distance = this.home.distance;
    this.yaw = this.home.yaw;
    this.pitch = this.home.pitch;
  }

  get up(): Vec3 {
    return this.upAxis === "Z" ? [0, 0, 1] : [0, 1, 0];
  }

  /** The eye on its sphere: with Y up, yaw 0 and pitch 0 put it on +Z of the target (looking along -Z). */
  eye(): Vec3 {
    const c = Math.cos(this.pitch);
    const [a, b, h] = [c * Math.sin(this.yaw), c * Math.cos(this.yaw), Math.sin(this.pitch)];
    const offset: Vec3 = this.upAxis === "Z" ? [a, -b, h] : [a, h, b];
    const [tx, ty, tz] = this.target;
    return [tx + this.distance * offset[0], ty + this.distance * offset[1], tz + this.distance * offset[2]];
  }

  view(): CameraView {
    return { eye: this.eye(), target: [...this.target], up: this.up, fovYDegrees: this.fovYDegrees };
  }

  orbit(dYaw: number, dPitch: number): void {
    const limit = Math.PI / 2 - 0.01;
    this.yaw = (this.yaw + dYaw) % (2 * Math.PI);
    this.pitch = Math.min(limit, Math.max(-limit, this.pitch + dPitch));
  }

  /** Multiply the distance by ``factor`` (< 1 moves closer), kept within reason of the asset's size. */
  zoom(factor: number): void {
    const r = this.radius;
    this.distance = Math.min(50 * r, Math.max(0.05 * r, this.distance * factor));
  }

  /** Move the target in the image plane by fractions of the view's height. */
  pan(dx: number, dy: number): void {
    const [, right, up] = cameraFrame(this.view());
    const span = 2 * this.distance * Math.tan((this.fovYDegrees * Math.PI) / 360);
    for (let k = 0; k < 3; k++) this.target[k] += (-dx * right[k] + dy * up[k]) * span;
  }
}
