// The MANI section (docs/bundle-format.md §6.1): the proto3 JSON mapping of nbvh.v1.BundleManifest
// (proto/nbvh/v1/manifest.proto). A reader must refuse a manifest that is not valid proto3 JSON of that message and
// must ignore members it does not know, accepting both the proto field names and their lowerCamelCase JSON names.
// parseManifest checks the value of every known member against its proto type and returns the manifest with proto
// field names (snake_case) and JavaScript values (64-bit integers as numbers: the preview only displays them).

type Scalar = "string" | "uint32" | "uint64" | "double";
type FieldType = Scalar | { message: string } | { map: Scalar };
interface Field {
  type: FieldType;
  repeated?: boolean;
}

const MESSAGES: Record<string, Record<string, Field>> = {
  Vec3: { x: { type: "double" }, y: { type: "double" }, z: { type: "double" } },
  Bounds: { min: { type: { message: "Vec3" } }, max: { type: { message: "Vec3" } } },
  HashGridConfig: {
    levels: { type: "uint32" },
    features_per_level: { type: "uint32" },
    log2_table_size: { type: "uint32" },
    base_resolution: { type: "uint32" },
    per_level_scale: { type: "double" },
  },
  MlpConfig: { width: { type: "uint32" }, hidden_layers: { type: "uint32" } },
  ModelConfig: {
    grid: { type: { message: "HashGridConfig" } },
    mlp: { type: { message: "MlpConfig" } },
    points_per_segment: { type: "uint32" },
    parameter_count: { type: "uint64" },
  },
  OutputHead: { name: { type: "string" }, channels: { type: "uint32" }, meaning: { type: "string" } },
  LodCut: { lod: { type: "uint32" }, node_count: { type: "uint32" }, leaf_count: { type: "uint32" } },
  SourceAsset: {
    name: { type: "string" },
    sha256: { type: "string" },
    format: { type: "string" },
    triangles: { type: "uint64" },
    vertices: { type: "uint64" },
    full_bvh_nodes: { type: "uint64" },
    in_memory_bytes: { type: "uint64" },
    meters_per_unit: { type: "double" },
    up_axis: { type: "string" },
    import_warnings: { type: "string", repeated: true },
    variants: { type: "string", repeated: true },
    subdivision: { type: "string" },
    subdivision_tolerance: { type: "double" },
  },
  TrainingStats: {
    steps: { type: "uint64" },
    batch_size: { type: "uint64" },
    seconds: { type: "double" },
    device: { type: "string" },
    seed: { type: "uint64" },
    final_loss: { type: "double" },
    final_losses: { type: { map: "double" } },
    preset: { type: "string" },
    config_json: { type: "string" },
  },
  Accuracy: {
    rays: { type: "uint64" },
    hit_agreement: { type: "double" },
    depth_error_rel_diag: { type: "double" },
    normal_error_deg: { type: "double" },
    albedo_mae: { type: "double" },
    lod: { type: "uint32" },
  },
  Quality: {
    flip: { type: "double" },
    hit_mismatch: { type: "double" },
    depth_error_rel_diag: { type: "double" },
    normal_error_deg: { type: "double" },
    albedo_psnr_db: { type: "double" },
    views: { type: "uint32" },
    width: { type: "uint32" },
    height: { type: "uint32" },
    stopped_by: { type: "string" },
    target_flip: { type: "double" },
    max_bytes: { type: "uint64" },
    budget: { type: "string" },
  },
  BundleManifest: {
    schema: { type: "string" },
    format_major: { type: "uint32" },
    format_minor: { type: "uint32" },
    producer: { type: "string" },
    created_utc: { type: "string" },
    source: { type: { message: "SourceAsset" } },
    asset_bounds: { type: { message: "Bounds" } },
    normalization_bounds: { type: { message: "Bounds" } },
    model: { type: { message: "ModelConfig" } },
    outputs: { type: { message: "OutputHead" }, repeated: true },
    lods: { type: { message: "LodCut" }, repeated: true },
    node_count: { type: "uint32" },
    training: { type: { message: "TrainingStats" } },
    accuracy: { type: { message: "Accuracy" }, repeated: true },
    bundle_bytes: { type: "uint64" },
    onnx_opset: { type: "string" },
    quality: { type: { message: "Quality" } },
  },
};

/** A decoded manifest: proto field names, values as JSON types (nested messages as objects). */
export type Manifest = Record<string, unknown>;

export class ManifestError extends Error {}

function lowerCamel(name: string): string {
  return name.replace(/_([a-z0-9])/g, (_m, c: string) => c.toUpperCase());
}

const UINT32_MAX = 4294967295;
const UINT64_MAX = 18446744073709551615n;

function integer(value: unknown, max: bigint, where: string): number {
  // proto3 JSON accepts integers as numbers or as decimal strings (64-bit ones are written as strings).
  let big: bigint;
  if (typeof value === "number") {
    if (!Number.isInteger(value)) throw new ManifestError(`${where}: ${value} is not an integer`);
    big = BigInt(value);
  } else if (typeof value === "string" && /^-?\d+$/.test(value)) {
    big = BigInt(value);
  } else {
    throw new ManifestError(`${where}: ${JSON.stringify(value)} is not an integer`);
  }
  if (big < 0n || big > max) throw new ManifestError(`${where}: ${big} is out of range`);
  return Number(big);
}

function scalar(type: Scalar, value: unknown, where: string): unknown {
  switch (type) {
    case "string":
      if (typeof value !== "string") throw new ManifestError(`${where}: expected a string`);
      return value;
    case "uint32":
      return integer(value, BigInt(UINT32_MAX), where);
    case "uint64":
      return integer(value, UINT64_MAX, where);
    case "double":
      if (typeof value === "number") return value;
      if (value === "NaN") return NaN;
      if (value === "Infinity") return Infinity;
      if (value === "-Infinity") return -Infinity;
      if (typeof value === "string" && value.trim() !== "" && Number.isFinite(Number(value))) return Number(value);
      throw new ManifestError(`${where}: ${JSON.stringify(value)} is not a number`);
  }
}

function isObject(value: unknown): value is Record<string, unknown> {
  return typeof value === "object" && value !== null && !Array.isArray(value);
}

function single(field: Field, value: unknown, where: string): unknown {
  const type = field.type;
  if (typeof type === "string") return scalar(type, value, where);
  if ("message" in type) return message(type.message, value, where);
  if (!isObject(value)) throw new ManifestError(`${where}: expected an object (a map)`);
  const out: Record<string, unknown> = {};
  for (const [key, item] of Object.entries(value)) out[key] = scalar(type.map, item, `${where}.${key}`);
  return out;
}

function message(name: string, value: unknown, where: string): Record<string, unknown> {
  if (!isObject(value)) throw new ManifestError(`${where}: expected a JSON object (${name})`);
  const out: Record<string, unknown> = {};
  for (const [fieldName, field] of Object.entries(MESSAGES[name])) {
    const camel = lowerCamel(fieldName);
    const present = [fieldName, camel].filter((key) => key in value && value[key] !== null);
    if (present.length === 0) continue;
    if (present.length === 2 && camel !== fieldName) {
      throw new ManifestError(`${where}: ${fieldName} is given twice (as ${fieldName} and ${camel})`);
    }
    const item = value[present[0]];
    const path = `${where}.${fieldName}`;
    if (field.repeated) {
      if (!Array.isArray(item)) throw new ManifestError(`${path}: expected a list`);
      out[fieldName] = item.map((element, i) => single(field, element, `${path}[${i}]`));
    } else {
      out[fieldName] = single(field, item, path);
    }
  }
  return out;
}

/** Parse the MANI bytes; throws ManifestError saying which member is wrong. */
export function parseManifest(bytes: Uint8Array): Manifest {
  let text: string;
  try {
    text = new TextDecoder("utf-8", { fatal: true }).decode(bytes);
  } catch {
    throw new ManifestError("the manifest is not UTF-8");
  }
  let document: unknown;
  try {
    document = JSON.parse(text);
  } catch (exc) {
    throw new ManifestError(`the manifest is not JSON: ${(exc as Error).message}`);
  }
  return message("BundleManifest", document, "manifest");
}
