// The console's build: index.html (the app) plus any *.html page the preview adds under src/preview/, into dist/,
// which nbvh-server serves at /ui (server/console_app.py). onnxruntime-web loads its WebAssembly at run time from
// a URL rather than through the bundler, so its CPU build (.wasm and the .mjs loader beside it) is copied to
// dist/ort/ as is, once; the preview points ort.env.wasm.wasmPaths there. See docs/console.md.
import { copyFileSync, existsSync, mkdirSync, readdirSync } from "node:fs";
import { dirname, join, resolve } from "node:path";
import { fileURLToPath } from "node:url";
import { defineConfig, type Plugin } from "vite";

const here = dirname(fileURLToPath(import.meta.url));
const ortDist = join(here, "node_modules", "onnxruntime-web", "dist");
/** The WASM execution provider's files: the SIMD + threads build and its loader (no WebGPU/JSEP build). */
const ORT_FILES = ["ort-wasm-simd-threaded.wasm", "ort-wasm-simd-threaded.mjs"];

function copyOrtRuntime(): Plugin {
  return {
    name: "nbvh-copy-ort-runtime",
    apply: "build",
    // onnxruntime-web names its .wasm through new URL(..., import.meta.url) as a fallback for when wasmPaths is
    // not set, so Vite would emit a second 15 MB copy under assets/; the preview sets wasmPaths to ort/, and that
    // copy is never fetched.
    generateBundle(_options, bundle) {
      for (const name of Object.keys(bundle)) {
        if (/^assets\/ort-wasm[^/]*\.wasm$/.test(name)) delete bundle[name];
      }
    },
    writeBundle(options) {
      const out = join(options.dir ?? join(here, "dist"), "ort");
      mkdirSync(out, { recursive: true });
      for (const name of ORT_FILES) {
        const from = join(ortDist, name);
        if (!existsSync(from)) throw new Error(`onnxruntime-web has no ${name}: run npm ci in server/console`);
        copyFileSync(from, join(out, name));
      }
    },
  };
}

/** index.html and the preview's own pages (src/preview/*.html), when it has any. */
function pages(): Record<string, string> {
  const input: Record<string, string> = { main: resolve(here, "index.html") };
  const preview = join(here, "src", "preview");
  if (existsSync(preview)) {
    for (const name of readdirSync(preview)) {
      if (name.endsWith(".html")) input[`preview-${name.slice(0, -5)}`] = join(preview, name);
    }
  }
  return input;
}

export default defineConfig({
  base: "/ui/",
  plugins: [copyOrtRuntime()],
  build: {
    outDir: "dist",
    emptyOutDir: true,
    target: "es2022",
    sourcemap: true,
    rollupOptions: { input: pages() },
  },
});
