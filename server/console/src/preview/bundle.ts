// A reader of .nbvh bundles written from docs/bundle-format.md alone: the file header (§3), the CRC-32 (§4), the
// section table (§5), the MANI, MODL, NODE, WGHT and ONNX sections (§6) and every check of §9, in that order and
// with the same error codes as the reference reader. Versions 1.0 to 1.2 (constant albedo, int8 weights with
// their float32 scales, the point-normal MLP).

import { crc32 } from "./crc32";
import { ManifestError, parseManifest, type Manifest } from "./manifest";

export const FORMAT_MAJOR = 1;
export const FORMAT_MINOR = 2;
export const DEFAULT_MAX_BYTES = 8 * 2 ** 30;

export type BundleErrorCode =
  | "unreadable"
  | "truncated"
  | "too_large"
  | "not_a_bundle"
  | "future_version"
  | "unsupported"
  | "corrupt";

/** A refused bundle: ``code`` is the reference reader's BundleError.code (§9). */
export class BundleError extends Error {
  constructor(
    readonly code: BundleErrorCode,
    message: string,
  ) {
    super(message);
    this.name = "BundleError";
  }
}

export const DTYPE_FP16 = 1;
export const DTYPE_INT8 = 2;
export const DTYPE_FP32 = 3;
const DTYPE_NAMES: Record<number, string> = { [DTYPE_FP16]: "fp16", [DTYPE_INT8]: "int8", [DTYPE_FP32]: "fp32" };
const DTYPE_SIZE: Record<number, number> = { [DTYPE_FP16]: 2, [DTYPE_INT8]: 1, [DTYPE_FP32]: 4 };

const MAGIC = [0x89, 0x4e, 0x42, 0x56, 0x48, 0x0d, 0x0a, 0x1a];
const HEADER_SIZE = 64;
const SECTION_ENTRY_SIZE = 32;
const MAX_SECTIONS = 64;
const ALIGNMENT = 64;
const MODL_SIZE = 624;
const MAX_LEVELS = 16;
const MAX_TENSORS = 16;
const LEVEL_TABLE = 112;
const TENSOR_TABLE = 368;
const NODE_SIZE = 32;
const REQUIRED = ["MANI", "MODL", "NODE", "WGHT", "ONNX"];
const FLAG_CONSTANT_ALBEDO = 1;
const FLAG_POINT_NORMALS = 2;

export type Vec3 = [number, number, number];

/** One grid level of the MODL level table (§6.2). */
export interface GridLevel {
  resolution: number;
  entries: number;
  entryOffset: number;
  dense: boolean;
}

/** One matrix inside WGHT (§6.2 tensor table). */
export interface TensorEntry {
  offset: number;
  rows: number;
  cols: number;
  dtype: number;
}

/** The MODL section: everything needed to evaluate the network (§6.2). */
export interface ModelHeader {
  levels: number;
  featuresPerLevel: number;
  log2TableSize: number;
  baseResolution: number;
  pointsPerSegment: number;
  mlpWidth: number;
  mlpHiddenLayers: number;
  outputCount: number;
  lodCount: number;
  nodeCount: number;
  gridEntries: number;
  flags: number;
  /** Linear RGB of every closest hit when flag bit 0 is set (1.1), else null. */
  constantAlbedo: Vec3 | null;
  perLevelScale: number;
  normMin: Vec3;
  normMax: Vec3;
  depthEpsilon: number;
  normalScale: number;
  selfHitGuard: number;
  /** Point-normal MLP (1.2, flag bit 1): its width and hidden layers, both 0 without one. */
  pointNormalWidth: number;
  pointNormalLayers: number;
  grid: GridLevel[];
  tensors: TensorEntry[];
  gridDtype: number;
  mlpDtype: number;
}

/** The cut BVH of the NODE section (§6.3) as flat arrays; node 0 is the root, children are consecutive. */
export interface NodeArrays {
  count: number;
  /** (count x 3) box minima, world units. */
  bmin: Float32Array;
  /** (count x 3) box maxima. */
  bmax: Float32Array;
  /** Index of the first child; 0 for none. */
  child: Uint32Array;
  /** Coarsest LoD at which the node is part of the tree. */
  lod: Uint8Array;
}

export interface SectionInfo {
  offset: number;
  size: number;
}

/** Level `l`'s table entry by the rule of §6.2, from the stored f32 scale (read as a double). */
export function gridLevels(levels: number, log2Table: number, base: number, scale: number): GridLevel[] {
  const table = 2 ** log2Table;
  const out: GridLevel[] = [];
  let offset = 0;
  for (let l = 0; l < levels; l++) {
    const resolution = Math.max(2, Math.floor(base * Math.pow(scale, l) + 1e-9));
    const dense = resolution ** 3 <= table;
    const entries = dense ? resolution ** 3 : table;
    out.push({ resolution, entries, entryOffset: offset, dense });
    offset += entries;
  }
  return out;
}

/** (out, in) of every layer in tensor-table order: the chord MLP, then the point-normal MLP. */
export function layerShapes(m: ModelHeader): Array<[number, number]> {
  const chord = [m.pointsPerSegment * m.levels * m.featuresPerLevel];
  for (let i = 0; i < m.mlpHiddenLayers; i++) chord.push(m.mlpWidth);
  chord.push(m.outputCount);
  const shapes: Array<[number, number]> = [];
  for (let i = 0; i + 1 < chord.length; i++) shapes.push([chord[i + 1], chord[i]]);
  if (m.pointNormalLayers > 0) {
    const dims = [m.levels * m.featuresPerLevel];
    for (let i = 0; i < m.pointNormalLayers; i++) dims.push(m.pointNormalWidth);
    dims.push(3);
    for (let i = 0; i + 1 < dims.length; i++) shapes.push([dims[i + 1], dims[i]]);
  }
  return shapes;
}

/** (rows, cols, dtype) of every tensor of the table: the network's, then the scales of the int8 ones (§6.2). */
export function expectedTensorSpecs(m: ModelHeader): Array<[number, number, number]> {
  const layers = layerShapes(m);
  const specs: Array<[number, number, number]> = [[m.gridEntries, m.featuresPerLevel, m.gridDtype]];
  for (const [rows, cols] of layers) specs.push([rows, cols, m.mlpDtype]);
  if (m.gridDtype === DTYPE_INT8) specs.push([m.levels, m.featuresPerLevel, DTYPE_FP32]);
  if (m.mlpDtype === DTYPE_INT8) specs.push([layers.reduce((sum, [rows]) => sum + rows, 0), 1, DTYPE_FP32]);
  return specs;
}

/** The ONNX initializer name of every tensor, in table order (§6.2, §6.5). */
export function tensorNames(m: ModelHeader): string[] {
  const names = ["grid_table"];
  for (let i = 0; i <= m.mlpHiddenLayers; i++) names.push(`layer${i}`);
  const normalLayers = m.pointNormalLayers > 0 ? m.pointNormalLayers + 1 : 0;
  for (let i = 0; i < normalLayers; i++) names.push(`normal_layer${i}`);
  if (m.gridDtype === DTYPE_INT8) names.push("grid_table_scale");
  if (m.mlpDtype === DTYPE_INT8) names.push("layer_scales");
  return names;
}

/** Tensors of the network (grid table and layers), before the scale tensors of int8 ones. */
export function networkTensorCount(m: ModelHeader): number {
  return 1 + layerShapes(m).length;
}

/** IEEE-754 binary16 to a number. */
export function halfToFloat(bits: number): number {
  const sign = bits & 0x8000 ? -1 : 1;
  const exponent = (bits >> 10) & 0x1f;
  const mantissa = bits & 0x3ff;
  if (exponent === 0) return sign * mantissa * 2 ** -24;
  if (exponent === 31) return mantissa ? NaN : sign * Infinity;
  return sign * (1 + mantissa / 1024) * 2 ** (exponent - 15);
}

/** A tensor's values as stored in ``weights`` (the WGHT section), copied so the typed array is aligned whatever the
 *  section's offset in the file. */
function readTensor(weights: Uint8Array, t: TensorEntry): Uint16Array | Int8Array | Float32Array {
  const copy = weights.slice(t.offset, t.offset + t.rows * t.cols * DTYPE_SIZE[t.dtype]);
  if (t.dtype === DTYPE_FP16) return new Uint16Array(copy.buffer);
  if (t.dtype === DTYPE_INT8) return new Int8Array(copy.buffer);
  return new Float32Array(copy.buffer);
}

/** A decoded, fully validated bundle. Sections are views of the caller's bytes. */
export class Bundle {
  constructor(
    readonly formatMajor: number,
    readonly formatMinor: number,
    readonly fileSize: number,
    readonly sections: Map<string, SectionInfo>,
    readonly manifest: Manifest,
    readonly model: ModelHeader,
    readonly nodes: NodeArrays,
    /** The WGHT section: what the ONNX graph's external initializers ("nbvh:WGHT") point into. */
    readonly weights: Uint8Array,
    readonly onnx: Uint8Array,
  ) {}

  /** Tensor ``index`` as stored: Uint16Array of fp16 bits, Int8Array or Float32Array (rows * cols values). */
  tensor(index: number): Uint16Array | Int8Array | Float32Array {
    return readTensor(this.weights, this.model.tensors[index]);
  }

  /** Network tensor ``index`` (0 grid table, 1.. layers) as float32 values with int8 scales applied (§7). */
  dequantized(index: number): Float32Array {
    const m = this.model;
    const t = m.tensors[index];
    const stored = this.tensor(index);
    const out = new Float32Array(t.rows * t.cols);
    for (let i = 0; i < out.length; i++) out[i] = t.dtype === DTYPE_FP16 ? halfToFloat(stored[i]) : stored[i];
    if (t.dtype !== DTYPE_INT8) return out;
    const gridInt8 = m.gridDtype === DTYPE_INT8;
    if (index === 0) {
      const scale = this.tensor(networkTensorCount(m)) as Float32Array; // (levels x F)
      for (let l = 0; l < m.levels; l++) {
        const level = m.grid[l];
        for (let r = level.entryOffset; r < level.entryOffset + level.entries; r++) {
          for (let j = 0; j < t.cols; j++) out[r * t.cols + j] *= scale[l * t.cols + j];
        }
      }
      return out;
    }
    const scale = this.tensor(networkTensorCount(m) + (gridInt8 ? 1 : 0)) as Float32Array;
    const first = layerShapes(m)
      .slice(0, index - 1)
      .reduce((sum, [rows]) => sum + rows, 0);
    for (let r = 0; r < t.rows; r++) {
      for (let c = 0; c < t.cols; c++) out[r * t.cols + c] = Math.fround(out[r * t.cols + c] * scale[first + r]);
    }
    return out;
  }
}

function corrupt(message: string): BundleError {
  return new BundleError("corrupt", message);
}

function readTag(bytes: Uint8Array, offset: number): string {
  return String.fromCharCode(...bytes.subarray(offset, offset + 4));
}

function parseSections(bytes: Uint8Array, maxBytes: number): [number, number, Map<string, SectionInfo>] {
  const size = bytes.length;
  if (size > maxBytes) throw new BundleError("too_large", `bundle is ${size} bytes, over the limit of ${maxBytes}`);
  if (size < HEADER_SIZE) throw new BundleError("truncated", `file is ${size} bytes, shorter than the 64-byte header`);
  const view = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
  if (MAGIC.some((b, i) => bytes[i] !== b)) throw new BundleError("not_a_bundle", "bad magic: not an .nbvh bundle");
  const major = view.getUint16(8, true);
  const minor = view.getUint16(10, true);
  if (major > FORMAT_MAJOR) {
    throw new BundleError(
      "future_version",
      `bundle format ${major}.${minor} is newer than this reader (${FORMAT_MAJOR}.${FORMAT_MINOR}); a newer reader is needed`,
    );
  }
  if (major < 1) throw new BundleError("unsupported", `bundle format ${major}.${minor} is not supported`);
  const header = bytes.slice(0, HEADER_SIZE);
  header.fill(0, 36, 40);
  if (crc32(header) !== view.getUint32(36, true)) throw corrupt("header checksum mismatch");
  const headerSize = view.getUint32(12, true);
  const entrySize = view.getUint32(32, true);
  if (headerSize !== HEADER_SIZE || entrySize !== SECTION_ENTRY_SIZE) {
    throw corrupt(`header size ${headerSize} / section entry size ${entrySize} unexpected`);
  }
  const fileSize = Number(view.getBigUint64(16, true));
  if (fileSize !== size) {
    throw new BundleError(
      size < fileSize ? "truncated" : "corrupt",
      `file is ${size} bytes but its header records ${fileSize}`,
    );
  }
  const count = view.getUint32(24, true);
  if (count < 1 || count > MAX_SECTIONS) throw corrupt(`section count ${count} out of range`);
  const tableOffset = view.getUint32(28, true);
  const tableEnd = tableOffset + count * entrySize;
  if (tableOffset < HEADER_SIZE || tableEnd > size) throw corrupt("section table lies outside the file");
  const sections = new Map<string, SectionInfo>();
  const spans: Array<[number, number, string]> = [];
  for (let i = 0; i < count; i++) {
    const at = tableOffset + i * entrySize;
    const tag = readTag(bytes, at);
    const offset = Number(view.getBigUint64(at + 8, true));
    const length = Number(view.getBigUint64(at + 16, true));
    if (sections.has(tag)) throw corrupt(`section ${tag} appears twice`);
    if (offset % ALIGNMENT !== 0 || offset < tableEnd || offset + length > size) {
      throw corrupt(`section ${tag} [${offset}, +${length}) is misaligned or outside the file`);
    }
    if (crc32(bytes.subarray(offset, offset + length)) !== view.getUint32(at + 24, true)) {
      throw corrupt(`section ${tag} checksum mismatch`);
    }
    sections.set(tag, { offset, size: length });
    spans.push([offset, offset + length, tag]);
  }
  spans.sort((a, b) => a[0] - b[0] || a[1] - b[1]);
  for (let i = 1; i < spans.length; i++) {
    if (spans[i][0] < spans[i - 1][1]) throw corrupt(`sections ${spans[i - 1][2]} and ${spans[i][2]} overlap`);
  }
  for (const tag of REQUIRED) if (!sections.has(tag)) throw corrupt(`required section ${tag} is missing`);
  return [major, minor, sections];
}

function parseModel(data: Uint8Array, weightsSize: number): ModelHeader {
  if (data.length !== MODL_SIZE) throw corrupt(`MODL section is ${data.length} bytes, expected ${MODL_SIZE}`);
  const v = new DataView(data.buffer, data.byteOffset, data.byteLength);
  const u32 = (offset: number) => v.getUint32(offset, true);
  const f32 = (offset: number) => v.getFloat32(offset, true);
  const vec = (offset: number): Vec3 => [f32(offset), f32(offset + 4), f32(offset + 8)];
  const flags = u32(48);
  const pointNormals = (flags & FLAG_POINT_NORMALS) !== 0;
  const m: ModelHeader = {
    levels: u32(0),
    featuresPerLevel: u32(4),
    log2TableSize: u32(8),
    baseResolution: u32(12),
    pointsPerSegment: u32(16),
    mlpWidth: u32(20),
    mlpHiddenLayers: u32(24),
    outputCount: u32(28),
    lodCount: u32(32),
    nodeCount: u32(36),
    gridEntries: u32(40),
    flags,
    constantAlbedo: null,
    perLevelScale: f32(64),
    normMin: vec(68),
    normMax: vec(80),
    depthEpsilon: f32(92),
    normalScale: f32(96),
    selfHitGuard: f32(100),
    pointNormalWidth: pointNormals ? u32(104) : 0,
    pointNormalLayers: pointNormals ? u32(108) : 0,
    grid: [],
    tensors: [],
    gridDtype: DTYPE_FP16,
    mlpDtype: DTYPE_FP16,
  };
  const tensorCount = u32(44);
  if (flags & FLAG_CONSTANT_ALBEDO) {
    const albedo = vec(52);
    if (!albedo.every((c) => Number.isFinite(c) && c >= 0 && c <= 1)) {
      throw corrupt(`MODL: constant albedo ${albedo.join(", ")} is not in [0, 1]`);
    }
    m.constantAlbedo = albedo;
  }
  const network = m.mlpHiddenLayers + 2 + (m.pointNormalLayers ? m.pointNormalLayers + 1 : 0);
  const finite = (x: number) => Number.isFinite(x);
  const checks: Array<[boolean, string]> = [
    [m.levels >= 1 && m.levels <= MAX_LEVELS, `levels = ${m.levels} (1..16)`],
    [m.featuresPerLevel >= 1 && m.featuresPerLevel <= 16, `features_per_level = ${m.featuresPerLevel} (1..16)`],
    [m.log2TableSize >= 4 && m.log2TableSize <= 26, `log2_table_size = ${m.log2TableSize} (4..26)`],
    [m.baseResolution >= 2 && m.baseResolution <= 65536, `base_resolution = ${m.baseResolution}`],
    [m.perLevelScale >= 1 && m.perLevelScale <= 4, `per_level_scale = ${m.perLevelScale}`],
    [m.pointsPerSegment >= 2 && m.pointsPerSegment <= 64, `points_per_segment = ${m.pointsPerSegment} (2..64)`],
    [
      m.mlpWidth >= 1 && m.mlpWidth <= 1024 && m.mlpHiddenLayers >= 1 && m.mlpHiddenLayers <= 16,
      `MLP ${m.mlpHiddenLayers} x ${m.mlpWidth}`,
    ],
    [m.outputCount === 8, `output_count = ${m.outputCount} (this version reads 8)`],
    [m.lodCount >= 1 && m.lodCount <= 16, `lod_count = ${m.lodCount} (1..16)`],
    [m.nodeCount >= 1, `node_count = ${m.nodeCount}`],
    [
      !pointNormals ||
        (m.pointNormalWidth >= 1 &&
          m.pointNormalWidth <= 1024 &&
          m.pointNormalLayers >= 1 &&
          m.pointNormalLayers <= 13),
      `point-normal MLP ${m.pointNormalLayers} x ${m.pointNormalWidth}`,
    ],
    [
      network <= tensorCount && tensorCount <= MAX_TENSORS,
      `tensor_count = ${tensorCount}, expected at least ${network}`,
    ],
    [
      [...m.normMin, ...m.normMax].every(finite) && m.normMax.every((hi, k) => hi > m.normMin[k]),
      "normalisation box is empty or not finite",
    ],
    [
      [m.depthEpsilon, m.normalScale, m.selfHitGuard].every(finite) && m.depthEpsilon > 0 && m.normalScale > 0,
      "depth epsilon / normal scale invalid",
    ],
  ];
  for (const [ok, what] of checks) if (!ok) throw corrupt(`MODL: invalid ${what}`);
  for (let i = 0; i < tensorCount; i++) {
    const at = TENSOR_TABLE + 16 * i;
    const entry = { offset: u32(at), rows: u32(at + 4), cols: u32(at + 8), dtype: u32(at + 12) };
    if (!(entry.dtype in DTYPE_SIZE)) {
      throw new BundleError(
        "unsupported",
        `MODL: tensor ${i} has dtype code ${entry.dtype}; this reader knows fp16 (1), int8 (2), fp32 (3)`,
      );
    }
    m.tensors.push(entry);
  }
  const dtypes = m.tensors.slice(0, network).map((t) => t.dtype);
  const storable = (d: number) => d === DTYPE_FP16 || d === DTYPE_INT8;
  if (!storable(dtypes[0]) || !storable(dtypes[1]) || dtypes.slice(1).some((d) => d !== dtypes[1])) {
    throw new BundleError(
      "unsupported",
      `MODL: the grid table and the layers must each be fp16 or int8, the layers all alike ` +
        `(got ${dtypes.map((d) => DTYPE_NAMES[d]).join(", ")})`,
    );
  }
  m.gridDtype = dtypes[0];
  m.mlpDtype = dtypes[1];
  const specs = expectedTensorSpecs({ ...m, gridEntries: 0 });
  if (tensorCount !== specs.length) {
    throw corrupt(`MODL: tensor_count = ${tensorCount}, expected ${specs.length} for these dtypes`);
  }
  const grid = gridLevels(m.levels, m.log2TableSize, m.baseResolution, m.perLevelScale);
  const implied = grid.reduce((sum, g) => sum + g.entries, 0);
  if (implied !== m.gridEntries) {
    throw corrupt(`MODL: grid has ${m.gridEntries} entries, its configuration implies ${implied}`);
  }
  for (let l = 0; l < m.levels; l++) {
    const at = LEVEL_TABLE + 16 * l;
    const g = grid[l];
    const stored = [u32(at), u32(at + 4), u32(at + 8), u32(at + 12)];
    if (stored.join() !== [g.resolution, g.entries, g.entryOffset, g.dense ? 1 : 0].join()) {
      throw corrupt(`MODL: level ${l} table (${stored.join(", ")}) disagrees with the configuration`);
    }
  }
  // Readers check the level table against the rule and then use the table's values (identical by now).
  m.grid = grid;
  expectedTensorSpecs(m).forEach(([rows, cols, dtype], i) => {
    const t = m.tensors[i];
    if (t.rows !== rows || t.cols !== cols || t.dtype !== dtype) {
      throw corrupt(
        `MODL: tensor ${i} is ${t.rows}x${t.cols} ${DTYPE_NAMES[t.dtype]}, expected ${rows}x${cols} ${DTYPE_NAMES[dtype]}`,
      );
    }
    const nbytes = rows * cols * DTYPE_SIZE[dtype];
    if (t.offset % DTYPE_SIZE[dtype] !== 0 || t.offset + nbytes > weightsSize) {
      throw corrupt(`MODL: tensor ${i} [${t.offset}, +${nbytes}) lies outside WGHT (${weightsSize} bytes)`);
    }
  });
  return m;
}

function parseNodes(data: Uint8Array, m: ModelHeader): NodeArrays {
  if (data.length % NODE_SIZE !== 0) throw corrupt(`NODE section is ${data.length} bytes, not a multiple of 32`);
  const count = data.length / NODE_SIZE;
  if (count !== m.nodeCount) throw corrupt(`NODE holds ${count} nodes, MODL says ${m.nodeCount}`);
  const v = new DataView(data.buffer, data.byteOffset, data.byteLength);
  const nodes: NodeArrays = {
    count,
    bmin: new Float32Array(3 * count),
    bmax: new Float32Array(3 * count),
    child: new Uint32Array(count),
    lod: new Uint8Array(count),
  };
  for (let i = 0; i < count; i++) {
    const at = NODE_SIZE * i;
    for (let k = 0; k < 3; k++) {
      nodes.bmin[3 * i + k] = v.getFloat32(at + 4 * k, true);
      nodes.bmax[3 * i + k] = v.getFloat32(at + 12 + 4 * k, true);
    }
    nodes.child[i] = v.getUint32(at + 24, true);
    nodes.lod[i] = v.getUint8(at + 28);
  }
  // Each check over the whole array in the reference reader's order, so the first failing rule is reported.
  const all = (test: (i: number) => boolean) => {
    for (let i = 0; i < count; i++) if (!test(i)) return false;
    return true;
  };
  const c = nodes.child;
  if (!all((i) => c[i] === 0 || c[i] + 1 < count)) throw corrupt("NODE: a child index points outside the node array");
  if (!all((i) => c[i] === 0 || c[i] > i)) {
    throw corrupt("NODE: a child precedes its parent (the tree must be stored top-down)");
  }
  if (!all((i) => nodes.lod[i] < m.lodCount)) throw corrupt(`NODE: a node's LoD is beyond lod_count ${m.lodCount}`);
  if (!nodes.bmin.every(Number.isFinite) || !nodes.bmax.every(Number.isFinite)) throw corrupt("NODE: non-finite box");
  if (!nodes.bmin.every((lo, k) => lo <= nodes.bmax[k])) throw corrupt("NODE: a box has min > max");
  return nodes;
}

/** Validate and decode a bundle held in memory (§9, checks 4..30). Throws BundleError. */
export function decodeBundle(bytes: Uint8Array, maxBytes: number = DEFAULT_MAX_BYTES): Bundle {
  const [major, minor, sections] = parseSections(bytes, maxBytes);
  const section = (tag: string) => {
    const s = sections.get(tag)!;
    return bytes.subarray(s.offset, s.offset + s.size);
  };
  const weights = section("WGHT");
  const model = parseModel(section("MODL"), weights.length);
  const nodes = parseNodes(section("NODE"), model);
  for (let index = networkTensorCount(model); index < model.tensors.length; index++) {
    const scales = readTensor(weights, model.tensors[index]) as Float32Array;
    if (!scales.every((s) => Number.isFinite(s) && s > 0)) {
      throw corrupt(`MODL: scale tensor ${index} holds a value that is not finite and positive`);
    }
  }
  let manifest: Manifest;
  try {
    manifest = parseManifest(section("MANI"));
  } catch (exc) {
    if (exc instanceof ManifestError) throw corrupt(`MANI: manifest is not valid nbvh.v1 JSON: ${exc.message}`);
    throw exc;
  }
  manifest.bundle_bytes = bytes.length;
  return new Bundle(major, minor, bytes.length, sections, manifest, model, nodes, weights, section("ONNX"));
}
