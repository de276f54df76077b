// Ray queries against a bundle, exactly as docs/bundle-format.md §8 states them: box chords (§8.2), the
// near-child-first traversal of the cut at a LoD with culling against the best hit (§8.3), leaf processing with
// the reversed chord for rays that start inside a box and its self-hit guard (§8.4), and the result (§8.5).
//
// The network is asynchronous (onnxruntime-web), so a ray's traversal is a small state machine: nextLeaf() walks
// the ray's stack to its next leaf, the caller gathers that leaf's chord from many rays into one network call, and
// processLeaf() applies the answer. §8.6 allows any such grouping: the result does not depend on it.

import type { ModelHeader, NodeArrays, Vec3 } from "./bundle";

/** One ray: o + t * dir for t in [tmin, tmax], against the cut at ``lod``. */
export interface Ray {
  origin: Vec3;
  direction: Vec3;
  tmin: number;
  tmax: number;
  lod: number;
}

/** The network's answer for one chord (§7.4, already decoded by the ONNX graph). */
export interface ChordAnswer {
  visibility: number;
  depth: number;
  normal: Vec3;
  albedo: Vec3;
}

/** A chord to ask the network about: world-space entry and exit points of a leaf box, and how to read the answer. */
export interface LeafChord {
  leaf: number;
  entry: Vec3;
  exit: Vec3;
  /** The leaf box's full chord of the ray's line, [ta, tb] (§8.2), not clipped to [tmin, tmax]. */
  ta: number;
  tb: number;
  /** The ray starts inside the box (ta < tmin): the chord runs from the exit back to the entry. */
  inside: boolean;
}

export interface HitRecord {
  hit: boolean;
  /** Ray parameter of the closest accepted hit; +inf on a miss. */
  t: number;
  normal: Vec3;
  albedo: Vec3;
}

/** The cut BVH of a bundle and the leaf test of §6.3. */
export class CutTree {
  constructor(readonly nodes: NodeArrays) {}

  get count(): number {
    return this.nodes.count;
  }

  /** A node is a leaf at LoD ``lod`` when it has no children or its children's lod > lod. */
  isLeaf(node: number, lod: number): boolean {
    const c = this.nodes.child[node];
    return c === 0 || this.nodes.lod[c] > lod;
  }

  /** The root box, [bmin, bmax]. */
  rootBox(): [Vec3, Vec3] {
    const { bmin, bmax } = this.nodes;
    return [
      [bmin[0], bmin[1], bmin[2]],
      [bmax[0], bmax[1], bmax[2]],
    ];
  }
}

/** 1 / d per axis, a component with |d| < 1e-30 first replaced by ±1e-30 of its sign (§8.2). */
export function safeInverse(d: Vec3): Vec3 {
  const inv = (x: number) => 1 / (Math.abs(x) < 1e-30 ? (x < 0 || Object.is(x, -0) ? -1e-30 : 1e-30) : x);
  return [inv(d[0]), inv(d[1]), inv(d[2])];
}

/** [t0, t1] of the ray's line through box ``node`` (§8.2); empty when t0 > t1. */
export function slab(tree: CutTree, node: number, o: Vec3, inv: Vec3): [number, number] {
  const { bmin, bmax } = tree.nodes;
  let t0 = -Infinity;
  let t1 = Infinity;
  for (let k = 0; k < 3; k++) {
    const a = (bmin[3 * node + k] - o[k]) * inv[k];
    const b = (bmax[3 * node + k] - o[k]) * inv[k];
    t0 = Math.max(t0, Math.min(a, b));
    t1 = Math.min(t1, Math.max(a, b));
  }
  return [t0, t1];
}

function isValid(ray: Ray): boolean {
  const finite = [...ray.origin, ...ray.direction].every(Number.isFinite);
  const nonzero = ray.direction.some((x) => x !== 0);
  return finite && nonzero && !Number.isNaN(ray.tmin) && !Number.isNaN(ray.tmax);
}

/** The traversal state of one ray (§8.3) and its best hit so far. */
export class RayTraversal {
  private readonly inv: Vec3;
  private readonly dirLength: number;
  private readonly stackNode: number[] = [];
  private readonly stackNear: number[] = [];
  best: number;
  readonly result: HitRecord = { hit: false, t: Infinity, normal: [0, 0, 0], albedo: [0, 0, 0] };

  constructor(
    private readonly tree: CutTree,
    private readonly model: ModelHeader,
    readonly ray: Ray,
    private readonly anyHit: boolean = false,
  ) {
    this.inv = safeInverse(ray.direction);
    this.dirLength = Math.hypot(...ray.direction);
    this.best = ray.tmax;
    if (isValid(ray)) this.pushIfOverlapping(0); // an invalid ray misses (§8.1): it starts with an empty stack
  }

  /** The box overlaps the ray: t0 <= t1, t1 >= tmin and t0 <= tmax. */
  private overlaps(t0: number, t1: number): boolean {
    return t0 <= t1 && t1 >= this.ray.tmin && t0 <= this.ray.tmax;
  }

  private pushIfOverlapping(node: number): void {
    const [t0, t1] = slab(this.tree, node, this.ray.origin, this.inv);
    if (!this.overlaps(t0, t1)) return;
    this.stackNode.push(node);
    this.stackNear.push(Math.max(t0, this.ray.tmin));
  }

  /** Walk the stack to the next leaf not culled by the best hit; -1 when the traversal is over. */
  nextLeaf(): number {
    const { tree, ray } = this;
    while (this.stackNode.length > 0) {
      const node = this.stackNode.pop()!;
      const tNear = this.stackNear.pop()!;
      if (tNear > this.best) continue; // culled
      if (tree.isLeaf(node, ray.lod)) return node;
      const c = tree.nodes.child[node];
      const keyFirst = Math.max(slab(tree, c, ray.origin, this.inv)[0], ray.tmin);
      const keySecond = Math.max(slab(tree, c + 1, ray.origin, this.inv)[0], ray.tmin);
      const [near, far] = keyFirst <= keySecond ? [c, c + 1] : [c + 1, c]; // a tie goes to the first child
      this.pushIfOverlapping(far);
      this.pushIfOverlapping(near); // popped next
    }
    return -1;
  }

  /** The chord of ``leaf`` the network is asked about (§8.4). */
  chord(leaf: number): LeafChord {
    const { origin: o, direction: d, tmin } = this.ray;
    const [ta, tb] = slab(this.tree, leaf, o, this.inv);
    const inside = ta < tmin;
    const at = (t: number): Vec3 => [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]];
    return inside
      ? { leaf, entry: at(tb), exit: at(ta), ta, tb, inside }
      : { leaf, entry: at(ta), exit: at(tb), ta, tb, inside };
  }

  /** Apply the network's answer for ``chord``: accept it as the new best hit when §8.4 says so. */
  processLeaf(chord: LeafChord, answer: ChordAnswer): void {
    const { ta, tb, inside } = chord;
    const { tmin } = this.ray;
    const length = tb - ta; // in ray units
    // Δ of §7.4 (a world length) in ray units.
    const step = (answer.depth * (length * this.dirLength + this.model.depthEpsilon)) / this.dirLength;
    const tHit = inside ? tb - step : ta + step;
    const accept =
      answer.visibility > 0.5 &&
      tmin <= tHit &&
      tHit <= this.best &&
      (!inside || tHit - tmin >= this.model.selfHitGuard * length);
    if (!accept) return;
    this.best = tHit;
    this.result.hit = true;
    this.result.t = tHit;
    this.result.normal = answer.normal;
    this.result.albedo = this.model.constantAlbedo ?? answer.albedo; // §10.1
    if (this.anyHit) this.stackNode.length = this.stackNear.length = 0; // the first accepted leaf answers
  }
}

/** Answers for ``count`` chords: entry and exit are (count x 3) world-space points, float32. */
export type ChordEvaluator = (entry: Float32Array, exit: Float32Array, count: number) => Promise<ChordAnswers>;

/** The network's outputs for a batch of chords, as the ONNX graph returns them. */
export interface ChordAnswers {
  visibility: Float32Array;
  depth: Float32Array;
  normal: Float32Array;
  albedo: Float32Array;
}

export interface TraceOptions {
  /** Stop every ray at its first accepted leaf (an occlusion query; §8.4). */
  anyHit?: boolean;
  /** Most chords per network call (bounds memory). */
  batch?: number;
  /** Called between network calls; return false to abandon the trace (the renderer's camera moved). */
  keepGoing?: () => boolean;
}

/** Trace ``rays`` with one leaf per ray per round, each round's chords sent to the network in batches.
 *  Returns null when ``keepGoing`` stopped the trace. */
export async function traceRays(
  tree: CutTree,
  model: ModelHeader,
  rays: Ray[],
  evaluate: ChordEvaluator,
  options: TraceOptions = {},
): Promise<HitRecord[] | null> {
  const batch = options.batch ?? 1 << 14;
  const states = rays.map((ray) => new RayTraversal(tree, model, ray, options.anyHit ?? false));
  let active = states;
  while (active.length > 0) {
    const round: Array<[RayTraversal, LeafChord]> = [];
    for (const state of active) {
      const leaf = state.nextLeaf();
      if (leaf >= 0) round.push([state, state.chord(leaf)]);
    }
    for (let start = 0; start < round.length; start += batch) {
      if (options.keepGoing && !options.keepGoing()) return null;
      const part = round.slice(start, start + batch);
      const entry = new Float32Array(3 * part.length);
      const exit = new Float32Array(3 * part.length);
      part.forEach(([, chord], i) => {
        entry.set(chord.entry, 3 * i);
        exit.set(chord.exit, 3 * i);
      });
      const out = await evaluate(entry, exit, part.length);
      part.forEach(([state, chord], i) => {
        state.processLeaf(chord, {
          visibility: out.visibility[i],
          depth: out.depth[i],
          normal: [out.normal[3 * i], out.normal[3 * i + 1], out.normal[3 * i + 2]],
          albedo: [out.albedo[3 * i], out.albedo[3 * i + 1], out.albedo[3 * i + 2]],
        });
      });
    }
    active = round.map(([state]) => state);
  }
  return states.map((s) => s.result);
}
