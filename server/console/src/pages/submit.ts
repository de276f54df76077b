// Submit a job: one asset file, a folder (zipped here with fflate, so its textures and layers travel with it) or
// a .zip; the spec fields a person sets (preset, byte budget, target FLIP, steps, labels); the upload through
// XMLHttpRequest, whose upload events give the progress bar; then the page follows the new job.

import { unzipSync, zipSync } from "fflate";
import { ApiError, authHeaders, problemFromText, type Job, type JobSpec } from "../api";
import { announce, formatBytes, h } from "../dom";
import { errorBox } from "../ui";

/** worker/intake/formats.py: the importable types; a .zip of a folder is rooted at one of them. */
const ASSET_EXTENSIONS = ["gltf", "glb", "obj", "ply", "stl", "usda", "usdc", "usd", "usdz"];
const PRESETS = [
  ["tiny", "tiny: seconds, for trying the service"],
  ["fast", "fast: CPU minutes (default)"],
  ["balanced", "balanced"],
  ["paper", "paper: the paper's recipe, for a GPU"],
];

interface Chosen {
  name: string;
  /** The bytes to upload: the file, or the zip made of a folder. */
  blob: Blob;
  /** For a zip: its asset files, one of which is the root_file. */
  assets: string[];
}

/** A fresh Idempotency-Key: 128 random bits in hex. (crypto.randomUUID exists only in secure contexts, and a
 * server may be reached over plain HTTP on a private network; getRandomValues works everywhere.) */
function submissionId(): string {
  const bytes = crypto.getRandomValues(new Uint8Array(16));
  return Array.from(bytes, (b) => b.toString(16).padStart(2, "0")).join("");
}

const extension = (name: string) => (name.includes(".") ? name.split(".").pop()!.toLowerCase() : "");

/** Reads every file under a dropped folder entry, with its path relative to the folder's parent. */
async function readEntry(entry: FileSystemEntry, out: Map<string, File>): Promise<void> {
  if (entry.isFile) {
    const file = await new Promise<File>((ok, fail) => (entry as FileSystemFileEntry).file(ok, fail));
    out.set(entry.fullPath.replace(/^\//, ""), file);
    return;
  }
  const reader = (entry as FileSystemDirectoryEntry).createReader();
  for (;;) {
    const batch = await new Promise<FileSystemEntry[]>((ok, fail) => reader.readEntries(ok, fail));
    if (!batch.length) break; // readEntries answers at most 100 at a time
    for (const child of batch) await readEntry(child, out);
  }
}

/** A folder's files as one .zip, paths relative to the folder itself. */
export async function zipFolder(name: string, files: Map<string, File>): Promise<Chosen> {
  const entries: Record<string, Uint8Array> = {};
  const prefix = `${name}/`;
  for (const [path, file] of files) {
    const inner = path.startsWith(prefix) ? path.slice(prefix.length) : path;
    entries[inner] = new Uint8Array(await file.arrayBuffer());
  }
  const assets = Object.keys(entries).filter((p) => ASSET_EXTENSIONS.includes(extension(p))).sort();
  // Images and USD crate files are compressed already; level 1 keeps zipping a big folder quick.
  const bytes = zipSync(entries, { level: 1 });
  return { name: `${name}.zip`, blob: new Blob([bytes], { type: "application/zip" }), assets };
}

/** The files inside a .zip the user chose, from its directory (the root_file choices); nothing is inflated. */
async function zipMembers(file: File): Promise<string[]> {
  const names: string[] = [];
  try {
    unzipSync(new Uint8Array(await file.arrayBuffer()), {
      filter: (member) => {
        if (!member.name.endsWith("/")) names.push(member.name);
        return false;
      },
    });
  } catch {
    return []; // not a readable zip: the server says what is wrong with it
  }
  return names;
}

export async function renderSubmit(main: HTMLElement, scope: AbortSignal): Promise<void> {
  document.title = "Submit a job · nbvh console";
  let chosen: Chosen | null = null;

  const fileInput = h("input", { type: "file", id: "asset-file", accept: [".zip", ...ASSET_EXTENSIONS.map((e) => `.${e}`)].join(",") });
  const folderInput = h("input", { type: "file", id: "asset-folder", webkitdirectory: true, multiple: true });
  const summary = h("p", { id: "chosen", "aria-live": "polite" }, "No asset chosen yet.");
  const rootSelect = h("select", { id: "root-file", name: "root_file" });
  const rootField = h(
    "div",
    { class: "field", hidden: true },
    h("label", { for: "root-file" }, "Asset file inside the archive"),
    rootSelect,
  );
  const drop = h(
    "div",
    { class: "dropzone", id: "dropzone", tabindex: "0", role: "button", "aria-describedby": "dropzone-help" },
    h("p", {}, h("strong", {}, "Drop a file, a folder or a .zip here")),
    h("p", { id: "dropzone-help" }, "or press Enter to choose a file. Folders are zipped in this page before the upload."),
  );

  const setChosen = (c: Chosen | null, error?: string) => {
    chosen = c;
    rootSelect.replaceChildren(...(c?.assets ?? []).map((a) => h("option", { value: a }, a)));
    rootField.hidden = !c || c.assets.length < 2;
    summary.replaceChildren(
      error ? h("span", { class: "problem-inline" }, error) : c ? `Chosen: ${c.name} (${formatBytes(c.blob.size)})` : "No asset chosen yet.",
    );
    if (c && !nameInput.value) nameInput.placeholder = c.name;
  };
  const chooseFile = async (file: File) => {
    const ext = extension(file.name);
    if (ext === "zip") {
      const names = await zipMembers(file);
      setChosen({ name: file.name, blob: file, assets: names.filter((n) => ASSET_EXTENSIONS.includes(extension(n))).sort() });
    } else if (ASSET_EXTENSIONS.includes(ext)) {
      setChosen({ name: file.name, blob: file, assets: [] });
    } else {
      setChosen(null, `${file.name} is not an asset: choose ${ASSET_EXTENSIONS.map((e) => "." + e).join(", ")} or .zip`);
    }
  };
  fileInput.addEventListener("change", () => {
    if (fileInput.files?.[0]) void chooseFile(fileInput.files[0]);
  });
  folderInput.addEventListener("change", async () => {
    const files = new Map<string, File>();
    for (const f of Array.from(folderInput.files ?? [])) files.set(f.webkitRelativePath || f.name, f);
    if (!files.size) return;
    const top = [...files.keys()][0].split("/")[0];
    summary.replaceChildren(`Zipping ${files.size} files…`);
    setChosen(await zipFolder(top, files));
  });
  drop.addEventListener("click", () => fileInput.click());
  drop.addEventListener("keydown", (e) => {
    if (e.key === "Enter" || e.key === " ") {
      e.preventDefault();
      fileInput.click();
    }
  });
  drop.addEventListener("dragover", (e) => {
    e.preventDefault();
    drop.classList.add("over");
  });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", async (e) => {
    e.preventDefault();
    drop.classList.remove("over");
    const items = Array.from(e.dataTransfer?.items ?? []);
    const entry = items.length === 1 ? items[0].webkitGetAsEntry?.() : null;
    if (entry?.isDirectory) {
      const files = new Map<string, File>();
      summary.replaceChildren(`Reading the folder ${entry.name}…`);
      await readEntry(entry, files);
      summary.replaceChildren(`Zipping ${files.size} files…`);
      setChosen(await zipFolder(entry.name, files));
    } else if (e.dataTransfer?.files[0]) {
      await chooseFile(e.dataTransfer.files[0]);
    }
  });

  const nameInput = h("input", { id: "display-name", name: "display_name", maxlength: 200 });
  const preset = h("select", { id: "preset", name: "preset" }, ...PRESETS.map(([v, t]) => h("option", { value: v, selected: v === "fast" }, t)));
  const maxBytes = h("input", { id: "max-bytes", name: "max_bytes", type: "number", min: 16384, step: 1024, inputmode: "numeric", "aria-describedby": "max-bytes-help" });
  const targetFlip = h("input", { id: "target-flip", name: "target_flip", type: "number", min: 0, max: 0.999, step: "any", "aria-describedby": "target-flip-help" });
  const steps = h("input", { id: "steps", name: "steps", type: "number", min: 1, max: 1000000, step: 1, inputmode: "numeric" });
  const labels = h("textarea", { id: "labels", name: "labels", rows: 3, "aria-describedby": "labels-help", placeholder: "shot=sq010\nteam=env" });
  const progress = h("progress", { id: "upload-progress", max: 100, value: 0, hidden: true, "aria-label": "Upload progress" });
  const progressText = h("p", { id: "upload-status", "aria-live": "polite" });
  const feedback = h("div", {});
  const submit = h("button", { type: "submit", class: "primary" }, "Upload and start");

  const field = (label: string, input: HTMLElement, help?: string) =>
    h(
      "div",
      { class: "field" },
      h("label", { for: input.id }, label),
      input,
      help ? h("small", { id: `${input.id}-help` }, help) : null,
    );

  const form = h(
    "form",
    { class: "submit", "aria-labelledby": "submit-title", novalidate: true },
    h("h1", { id: "submit-title" }, "Submit a job"),
    h(
      "fieldset",
      {},
      h("legend", {}, "Asset"),
      drop,
      h("div", { class: "pick" }, h("label", { for: "asset-file" }, "File or .zip"), fileInput, h("label", { for: "asset-folder" }, "Folder"), folderInput),
      summary,
      rootField,
    ),
    h(
      "fieldset",
      {},
      h("legend", {}, "Job"),
      field("Name (optional)", nameInput),
      field("Preset", preset),
      field("Byte budget (optional)", maxBytes, "largest bundle in bytes, at least 16384"),
      field("Target FLIP (optional)", targetFlip, "stop training once the validation FLIP is at most this (0 to 1)"),
      field("Training steps (optional)", steps),
      field("Labels (optional)", labels, "key=value, one per line; the jobs list filters on them"),
    ),
    submit,
    progress,
    progressText,
    feedback,
  );
  main.append(form);

  form.addEventListener("submit", (e) => {
    e.preventDefault();
    feedback.replaceChildren();
    if (!chosen) {
      feedback.replaceChildren(errorBox(new ApiError(0, "No asset", "choose or drop a file, a folder or a .zip first", "")));
      drop.focus();
      return;
    }
    const spec: JobSpec = { preset: preset.value };
    if (nameInput.value.trim()) spec.display_name = nameInput.value.trim();
    if (maxBytes.value) spec.max_bytes = String(Math.round(Number(maxBytes.value)));
    if (targetFlip.value) spec.target_flip = Number(targetFlip.value);
    if (steps.value) spec.steps = Math.round(Number(steps.value));
    const pairs: Record<string, string> = {};
    for (const line of labels.value.split(/\n+/).map((l) => l.trim()).filter(Boolean)) {
      const eq = line.indexOf("=");
      if (eq <= 0) {
        feedback.replaceChildren(errorBox(new ApiError(0, "Bad label", `"${line}" is not key=value`, "")));
        labels.focus();
        return;
      }
      pairs[line.slice(0, eq).trim()] = line.slice(eq + 1).trim();
    }
    if (Object.keys(pairs).length) spec.labels = pairs;

    const body = new FormData();
    body.append("spec", JSON.stringify(spec));
    if (!rootField.hidden && rootSelect.value) body.append("root_file", rootSelect.value);
    else if (chosen.assets.length === 1) body.append("root_file", chosen.assets[0]);
    body.append("file", chosen.blob, chosen.name);

    const xhr = new XMLHttpRequest();
    xhr.open("POST", "/v1/jobs");
    for (const [k, v] of Object.entries(authHeaders())) xhr.setRequestHeader(k, v);
    xhr.setRequestHeader("Idempotency-Key", submissionId());
    submit.disabled = true;
    progress.hidden = false;
    progress.value = 0;
    xhr.upload.addEventListener("progress", (ev) => {
      if (!ev.lengthComputable) return;
      const pct = Math.round((100 * ev.loaded) / ev.total);
      progress.value = pct;
      progressText.textContent = `Uploading: ${pct}% (${formatBytes(ev.loaded)} of ${formatBytes(ev.total)})`;
    });
    xhr.addEventListener("load", () => {
      submit.disabled = false;
      if (xhr.status === 201) {
        const job = JSON.parse(xhr.responseText) as Job;
        progress.value = 100;
        progressText.textContent = "Uploaded; following the job.";
        announce("Upload complete; the job is queued");
        if (!scope.aborted) location.hash = `#/jobs/${job.id}`;
      } else {
        progress.hidden = true;
        progressText.textContent = "";
        feedback.replaceChildren(errorBox(problemFromText(xhr.status, xhr.statusText, xhr.responseText), "The upload was refused"));
      }
    });
    xhr.addEventListener("error", () => {
      submit.disabled = false;
      progress.hidden = true;
      feedback.replaceChildren(errorBox(new ApiError(0, "Network error", "the upload did not reach the server", "NETWORK")));
    });
    scope.addEventListener("abort", () => {
      if (xhr.readyState !== XMLHttpRequest.DONE) xhr.abort();
    });
    progressText.textContent = "Uploading…";
    xhr.send(body);
  });
}
