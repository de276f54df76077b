// The bundle's ONNX graph (§6.5) run by onnxruntime-web's WebAssembly backend. The graph is the whole network of
// §7 — chord points, the multiresolution hash-grid encoding, the MLP, the output decoding and, in 1.2 bundles,
// int8 dequantisation and the point-normal MLP — so the page evaluates nothing of §7 itself: it hands the graph
// the WGHT section as the external-data file its initializers name ("nbvh:WGHT") and feeds it chords.

import * as ort from "onnxruntime-web/wasm";

import type { Bundle } from "./bundle";
import type { ChordAnswers } from "./traversal";

/** external_data location of every weight initializer (§6.5). */
export const WEIGHTS_LOCATION = "nbvh:WGHT";

/** The highest ONNX IR version the bundled onnxruntime-web reads; §6.5 graphs need only IR 8 (opset 18). */
const ENGINE_MAX_IR_VERSION = 13;
/** The IR version that goes with opset 18, the only opset §6.5 graphs import. */
const OPSET_18_IR_VERSION = 8;

let configured = false;

/** Point onnxruntime-web at its WebAssembly files, which the build copies to <base>/ort/ (same origin), and run it
 *  single-threaded: threads need crossOriginIsolated, which the console's pages do not ask for. */
function configureRuntime(): void {
  if (configured) return;
  ort.env.wasm.wasmPaths = `${import.meta.env.BASE_URL}ort/`;
  ort.env.wasm.numThreads = 1;
  ort.env.wasm.proxy = false;
  configured = true;
}

function readVarint(bytes: Uint8Array, at: number): [number, number] {
  let value = 0;
  let scale = 1;
  for (let i = at; i < bytes.length && i < at + 10; i++) {
    value += (bytes[i] & 0x7f) * scale;
    scale *= 128;
    if ((bytes[i] & 0x80) === 0) return [value, i + 1];
  }
  throw new Error("the ONNX graph is not a protobuf message");
}

/** The graph with its ModelProto.ir_version (field 1, a varint) lowered to IR 8 when it declares a version the
 *  engine refuses. nbvh 0.1.0 writes the IR version of the onnx package that built the graph (14 with onnx 1.23),
 *  although an opset-18 graph with FLOAT16/INT8 initializers and external data uses nothing past IR 8. */
export function withReadableIrVersion(onnx: Uint8Array): Uint8Array {
  let at = 0;
  while (at < onnx.length) {
    const [key, valueAt] = readVarint(onnx, at);
    const field = Math.floor(key / 8);
    const wire = key & 7;
    if (field === 1 && wire === 0) {
      const [version, end] = readVarint(onnx, valueAt);
      if (version <= ENGINE_MAX_IR_VERSION) return onnx;
      const out = new Uint8Array(onnx.length - (end - valueAt) + 1);
      out.set(onnx.subarray(0, valueAt));
      out[valueAt] = OPSET_18_IR_VERSION; // a one-byte varint
      out.set(onnx.subarray(end), valueAt + 1);
      return out;
    }
    // Skip any other top-level field (ir_version is normally the first).
    if (wire === 0) at = readVarint(onnx, valueAt)[1];
    else if (wire === 1) at = valueAt + 8;
    else if (wire === 5) at = valueAt + 4;
    else if (wire === 2) {
      const [length, dataAt] = readVarint(onnx, valueAt);
      at = dataAt + length;
    } else throw new Error(`the ONNX graph has an unexpected protobuf wire type ${wire}`);
  }
  return onnx;
}

/** An onnxruntime-web session of a bundle's graph: chords in, the four decoded heads out. */
export class ChordNetwork {
  /** The last run queued: onnxruntime-web runs one call of a session at a time, and the page may ask for two at
   *  once (the progressive renderer and a test's fixed-view render). */
  private queue: Promise<unknown> = Promise.resolve();

  private constructor(private readonly session: ort.InferenceSession) {}

  static async create(bundle: Bundle): Promise<ChordNetwork> {
    configureRuntime();
    const session = await ort.InferenceSession.create(withReadableIrVersion(bundle.onnx), {
      executionProviders: ["wasm"],
      graphOptimizationLevel: "all",
      externalData: [{ path: WEIGHTS_LOCATION, data: bundle.weights }],
    });
    return new ChordNetwork(session);
  }

  /** Answers for ``count`` chords given as (count x 3) float32 entry and exit points. */
  async evaluate(entry: Float32Array, exit: Float32Array, count: number): Promise<ChordAnswers> {
    if (count === 0) {
      const none = new Float32Array(0);
      return { visibility: none, depth: none, normal: none, albedo: none };
    }
    const feeds = {
      entry: new ort.Tensor("float32", entry, [count, 3]),
      exit: new ort.Tensor("float32", exit, [count, 3]),
    };
    const run = this.queue.then(() => this.session.run(feeds));
    this.queue = run.catch(() => undefined);
    const out = await run;
    const data = (name: string) => out[name].data as Float32Array;
    return { visibility: data("visibility"), depth: data("depth"), normal: data("normal"), albedo: data("albedo") };
  }

  async release(): Promise<void> {
    await this.session.release();
  }
}
