// The quality report of a succeeded job: per view reference | neural | FLIP map | decimated | FLIP map (the
// files `nbvh-worker eval` writes, view00_reference.png, view00_neural_flip.png, ...), or, for a report that has
// only the job's preview strip (preview.png: reference | neural | difference, worker/fidelity/preview.py), that
// strip cut into its three panels; a slider and a flip-book between reference and neural; the metrics; the size
// accounting; and FLIP against bytes for every bundle of the same asset this tenant has.

import { api, type Job, type Report } from "../api";
import { formatBytes, formatNumber, h } from "../dom";
import { flipBytesPlot, type PlotPoint } from "../plot";
import { errorBox, jobTitle } from "../ui";
import { previewSection } from "../preview_mount";

export interface View {
  name: string;
  /** Panel -> image URL (an object URL of the fetched image). */
  panels: Map<string, string>;
}

const PANELS: [string, string][] = [
  ["reference", "Reference"],
  ["neural", "Neural"],
  ["neural_flip", "FLIP map (neural)"],
  ["decimated", "Decimated, same bytes"],
  ["decimated_flip", "FLIP map (decimated)"],
];
// The job's report views are named as nbvh-worker eval names them (view00_nbvh.png is the neural render).
const VIEW_FILE = /^view(\d+)_(reference|neural|nbvh|decimated)(_flip)?\.png$/;
const PANEL_OF_RENDER: Record<string, string> = { nbvh: "neural" };
const PREVIEW_PANELS = ["reference", "neural", "difference"];

/** The report's images as views, fetched with the token (an <img src> could not send it). */
async function loadViews(report: Report, scope: AbortSignal): Promise<View[]> {
  const views = new Map<string, View>();
  const urlOf = async (url: string) => URL.createObjectURL(await api.blob(url));
  for (const image of report.images) {
    const m = image.name.match(VIEW_FILE);
    if (!m) continue;
    const name = `View ${Number(m[1]) + 1}`;
    if (!views.has(name)) views.set(name, { name, panels: new Map() });
    views.get(name)!.panels.set(`${PANEL_OF_RENDER[m[2]] ?? m[2]}${m[3] ?? ""}`, await urlOf(image.url));
  }
  const preview = report.images.find((i) => i.name === "preview.png");
  if (!views.size && preview) {
    // One strip of three equal panels: cut it so that the reference and the neural render can be compared.
    const bitmap = await createImageBitmap(await api.blob(preview.url));
    const width = Math.floor(bitmap.width / 3);
    const panels = new Map<string, string>();
    for (const [i, panel] of PREVIEW_PANELS.entries()) {
      const canvas = new OffscreenCanvas(width, bitmap.height);
      canvas.getContext("2d")!.drawImage(bitmap, i * width, 0, width, bitmap.height, 0, 0, width, bitmap.height);
      panels.set(panel, URL.createObjectURL(await canvas.convertToBlob({ type: "image/png" })));
    }
    views.set("Preview", { name: "Preview", panels });
  }
  scope.addEventListener("abort", () => {
    for (const v of views.values()) for (const url of v.panels.values()) URL.revokeObjectURL(url);
  });
  return [...views.values()].sort((a, b) => a.name.localeCompare(b.name, undefined, { numeric: true }));
}

function panelLabel(key: string): string {
  if (key === "difference") return "Difference (red: shading error ×4, blue: hit mismatch)";
  return PANELS.find(([k]) => k === key)?.[1] ?? key;
}

/** Reference and neural stacked, the neural one revealed up to the slider; or alternating, as a flip-book. */
function comparison(view: View, scope: AbortSignal): HTMLElement {
  const ref = view.panels.get("reference");
  const neural = view.panels.get("neural");
  if (!ref || !neural) return h("p", {}, "This view has no reference and neural pair to compare.");
  const top = h("img", { src: neural, alt: "Neural render", class: "over" });
  const base = h("img", { src: ref, alt: "Reference render" });
  const slider = h("input", { type: "range", min: 0, max: 100, value: 50, id: "compare-slider", "aria-label": "Reference to neural: how much of the neural render is shown from the left" });
  const shown = h("output", { for: "compare-slider", id: "compare-output" });
  const set = (pct: number) => {
    top.style.clipPath = `inset(0 ${100 - pct}% 0 0)`;
    shown.textContent = `neural on the left ${pct}%, reference on the right ${100 - pct}%`;
  };
  slider.addEventListener("input", () => set(Number(slider.value)));
  set(50);
  let timer = 0;
  const flip = h("button", { type: "button", "aria-pressed": "false", id: "flip-book" }, "Flip-book");
  const which = h("p", { class: "which", "aria-live": "off" });
  flip.addEventListener("click", () => {
    if (timer) {
      window.clearInterval(timer);
      timer = 0;
      flip.setAttribute("aria-pressed", "false");
      slider.disabled = false;
      set(Number(slider.value));
      which.textContent = "";
      return;
    }
    flip.setAttribute("aria-pressed", "true");
    slider.disabled = true;
    let showNeural = false;
    const step = () => {
      showNeural = !showNeural;
      set(showNeural ? 100 : 0);
      which.textContent = showNeural ? "Showing: neural" : "Showing: reference";
    };
    step();
    timer = window.setInterval(step, 800);
  });
  scope.addEventListener("abort", () => window.clearInterval(timer));
  return h(
    "div",
    { class: "compare-block" },
    h("div", { class: "compare" }, base, top),
    h("div", { class: "compare-controls" }, h("label", { for: "compare-slider" }, "Neural ⟷ reference"), slider, flip),
    shown,
    which,
  );
}

function viewPanel(view: View, scope: AbortSignal): HTMLElement {
  const keys = view.panels.has("difference") ? PREVIEW_PANELS : PANELS.map(([k]) => k);
  return h(
    "div",
    {},
    h(
      "div",
      { class: "panels" },
      ...keys.map((k) => {
        const url = view.panels.get(k);
        return h(
          "figure",
          { "data-panel": k },
          url ? h("img", { src: url, alt: `${panelLabel(k)}, ${view.name}` }) : h("div", { class: "missing" }, "not in this report"),
          h("figcaption", {}, panelLabel(k)),
        );
      }),
    ),
    h("h3", {}, "Compare reference and neural"),
    comparison(view, scope),
  );
}

/** Tabs of the views; arrow keys, Home and End move between them (the ARIA tabs pattern). */
function viewTabs(views: View[], initial: number, scope: AbortSignal, onChange: (i: number) => void): HTMLElement {
  const panel = h("div", { role: "tabpanel", id: "view-panel", tabindex: "0" });
  const tabs = views.map((v, i) =>
    h("button", { type: "button", role: "tab", id: `view-tab-${i}`, "aria-controls": "view-panel" }, v.name),
  );
  let scoped = new AbortController();
  scope.addEventListener("abort", () => scoped.abort());
  const select = (i: number, focus = false) => {
    tabs.forEach((t, k) => {
      t.setAttribute("aria-selected", String(k === i));
      t.tabIndex = k === i ? 0 : -1;
    });
    panel.setAttribute("aria-labelledby", tabs[i].id);
    scoped.abort();
    scoped = new AbortController();
    panel.replaceChildren(viewPanel(views[i], scoped.signal));
    if (focus) tabs[i].focus();
    onChange(i);
  };
  tabs.forEach((t, i) => {
    t.addEventListener("click", () => select(i));
    t.addEventListener("keydown", (e) => {
      const next = { ArrowRight: i + 1, ArrowLeft: i - 1, Home: 0, End: tabs.length - 1 }[e.key];
      if (next === undefined) return;
      e.preventDefault();
      select((next + tabs.length) % tabs.length, true);
    });
  });
  const list = h("div", { role: "tablist", "aria-label": "Views" }, ...tabs);
  select(Math.min(Math.max(initial, 0), views.length - 1));
  return h("div", { class: "views" }, list, panel);
}

type Metrics = Record<string, unknown>;
const num = (m: Metrics, ...path: string[]): number | undefined => {
  let v: unknown = m;
  for (const p of path) v = v && typeof v === "object" ? (v as Metrics)[p] : undefined;
  return typeof v === "number" ? v : undefined;
};

function metricsTable(metrics: Metrics): HTMLElement {
  const q = (metrics.quality ?? {}) as Metrics;
  const accuracy = Array.isArray(metrics.accuracy) ? (metrics.accuracy as Metrics[]) : [];
  const rows: [string, string][] = [
    ["Mean FLIP of the validation renders (lower is better)", formatNumber(num(q, "flip"))],
    ["Pixels where only one render hits", formatNumber(num(q, "hit_mismatch"))],
    ["Depth error (fraction of the diagonal)", formatNumber(num(q, "depth_error_rel_diag"))],
    ["Normal error (degrees)", formatNumber(num(q, "normal_error_deg"), 2)],
    // Negative: not measured (an asset without textures has no albedo to compare).
    ["Albedo PSNR (dB)", (num(q, "albedo_psnr_db") ?? -1) >= 0 ? formatNumber(num(q, "albedo_psnr_db"), 2) : "—"],
    ["Validation views", q.views ? `${q.views} at ${q.width}×${q.height}` : "—"],
    ["Training stopped by", String(q.stopped_by ?? "—")],
    ["Triangles", formatNumber(num(metrics, "triangles"))],
    ["Cut nodes", formatNumber(num(metrics, "cut_nodes"))],
    ["Preview hit agreement", formatNumber(num(metrics, "preview", "pixel_hit_agreement"))],
    ["Report views: mean FLIP of the bundle", formatNumber(num(metrics, "report_views", "mean", "nbvh", "flip"))],
    [
      "Report views: mean FLIP of the decimated mesh at the same bytes",
      formatNumber(num(metrics, "report_views", "mean", "decimated", "flip")),
    ],
    ["Report views: decimated triangles", formatNumber(num(metrics, "report_views", "decimation", "triangles"))],
  ];
  for (const a of accuracy) {
    for (const [k, v] of Object.entries(a)) {
      if (typeof v === "number" && k !== "lod") rows.push([`LoD ${String(a.lod ?? "?")}: ${k.replace(/_/g, " ")} (held-out rays)`, formatNumber(v)]);
    }
  }
  for (const [k, v] of Object.entries((metrics.timings_s ?? {}) as Metrics)) {
    if (typeof v === "number") rows.push([`Time: ${k} (s)`, formatNumber(v, 2)]);
  }
  return h(
    "table",
    { class: "metrics" },
    h("caption", {}, "Metrics"),
    h("thead", {}, h("tr", {}, h("th", { scope: "col" }, "Metric"), h("th", { scope: "col" }, "Value"))),
    h("tbody", {}, ...rows.filter(([, v]) => v !== "—").map(([k, v]) => h("tr", {}, h("th", { scope: "row" }, k), h("td", {}, v)))),
  );
}

/** A bar ``fraction`` wide (set through the CSSOM: the page's CSP allows no style attributes). */
function barOf(fraction: number): HTMLElement {
  const bar = h("span", { class: "bar" });
  bar.style.width = `${Math.max(0, Math.min(1, fraction)) * 100}%`;
  return bar;
}

/** "12.5× smaller", or "2.3× larger" for an asset too small to gain from a bundle. */
export function ratioText(original: number, bundle: number): string {
  if (!original || !bundle) return "—";
  return original >= bundle ? `${(original / bundle).toFixed(1)}× smaller` : `${(bundle / original).toFixed(1)}× larger`;
}

function sizeAccounting(job: Job, metrics: Metrics): HTMLElement {
  const bundle = num(metrics, "bundle_bytes") ?? Number(job.bundle?.size ?? 0);
  const original = num(metrics, "original_bytes") ?? Number(job.bundle?.original_bytes ?? 0);
  const budget = Number(job.spec?.max_bytes ?? 0);
  const q = (metrics.quality ?? {}) as Metrics;
  const widest = Math.max(bundle, original, budget, 1);
  const bar = (label: string, value: number) =>
    h(
      "tr",
      {},
      h("th", { scope: "row" }, label),
      h("td", {}, formatBytes(value), ` (${formatNumber(value, 0)} bytes)`),
      h("td", { class: "bar-cell", "aria-hidden": "true" }, barOf(value / widest)),
    );
  return h(
    "table",
    { class: "sizes" },
    h("caption", {}, "Size accounting"),
    h("thead", {}, h("tr", {}, h("th", { scope: "col" }, "What"), h("th", { scope: "col" }, "Bytes"), h("th", { scope: "col" }, h("span", { class: "visually-hidden" }, "Bar")))),
    h(
      "tbody",
      {},
      bar("Original asset (in memory: triangles, BVH, textures)", original),
      bar("Neural bundle", bundle),
      budget ? bar("Byte budget asked for", budget) : null,
      h("tr", {}, h("th", { scope: "row" }, "Ratio"), h("td", { colspan: 2 }, ratioText(original, bundle))),
      q.budget ? h("tr", {}, h("th", { scope: "row" }, "How the budget was met"), h("td", { colspan: 2 }, String(q.budget))) : null,
    ),
  );
}

/** Every succeeded job of this tenant with the same asset bytes: (bytes, FLIP) from each one's report. */
async function sameAssetPoints(job: Job, scope: AbortSignal): Promise<PlotPoint[]> {
  const siblings: Job[] = [];
  let token = "";
  for (let page = 0; page < 10 && !scope.aborted; page++) {
    const got = await api.listJobs("state=SUCCEEDED", 500, token);
    siblings.push(...(got.jobs ?? []).filter((j) => j.asset_sha256 === job.asset_sha256 && !j.spec?.dry_run));
    token = got.next_page_token ?? "";
    if (!token) break;
  }
  const seen = new Set<string>();
  const points: PlotPoint[] = [];
  for (const j of siblings.slice(0, 40)) {
    const sha = j.bundle?.sha256 ?? j.id;
    if (seen.has(sha)) continue; // a cached job shares its bundle (and report) with the one it came from
    seen.add(sha);
    const metrics = j.id === job.id ? null : await api.report(j.id).then((r) => r.metrics).catch(() => null);
    const flip = j.id === job.id ? undefined : num(metrics ?? {}, "quality", "flip");
    points.push({ id: j.id, label: jobTitle(j), bytes: Number(j.bundle?.size ?? 0), flip: flip ?? NaN, current: j.id === job.id });
  }
  return points;
}

export async function renderReport(main: HTMLElement, id: string, params: URLSearchParams, scope: AbortSignal): Promise<void> {
  const job = await api.job(id);
  document.title = `Report: ${jobTitle(job)} · nbvh console`;
  main.append(
    h("p", { class: "crumbs" }, h("a", { href: "#/jobs" }, "Jobs"), " / ", h("a", { href: `#/jobs/${id}` }, jobTitle(job)), " / report"),
    h("h1", {}, `Quality report: ${jobTitle(job)}`),
  );
  let report: Report;
  try {
    report = await api.report(id);
  } catch (exc) {
    main.append(errorBox(exc, "No report"));
    return;
  }
  const metrics = report.metrics;
  if (metrics.dry_run) {
    main.append(h("p", {}, "A dry run: the import report, no bundle."), h("pre", { class: "json" }, JSON.stringify(metrics.import_report, null, 2)));
    return;
  }
  const views = await loadViews(report, scope);
  const viewsSection = h("section", { "aria-labelledby": "views-title" }, h("h2", { id: "views-title" }, "Views"));
  if (views.length) {
    viewsSection.append(
      viewTabs(views, Number(params.get("view") ?? 0), scope, (i) => {
        const q = new URLSearchParams(params);
        q.set("view", String(i));
        history.replaceState(null, "", `#/jobs/${id}/report?${q}`);
      }),
    );
  } else {
    const why = job.bundle?.scene_package
      ? "a scene package's report has no renders"
      : "the server that ran it stores no preview (nbvh-server serve --no-preview)";
    viewsSection.append(h("p", {}, `This report has no images: ${why}.`));
  }
  const plotSection = h("section", { "aria-labelledby": "plot-title" }, h("h2", { id: "plot-title" }, "FLIP against bytes, this asset"), h("p", {}, "Looking for other bundles of this asset…"));
  main.append(
    viewsSection,
    h("section", { "aria-labelledby": "numbers-title", class: "numbers" }, h("h2", { id: "numbers-title" }, "Numbers"), metricsTable(metrics), sizeAccounting(job, metrics)),
    plotSection,
  );
  const preview = previewSection(id, job);
  if (preview) main.append(preview);

  try {
    const points = await sameAssetPoints(job, scope);
    const own = points.find((p) => p.current);
    if (own) own.flip = num(metrics, "quality", "flip") ?? NaN;
    const scored = points.filter((p) => Number.isFinite(p.flip) && p.bytes > 0);
    if (scored.length >= 2) {
      plotSection.replaceChildren(plotSection.firstChild!, flipBytesPlot(scored));
    } else {
      plotSection.replaceChildren(
        plotSection.firstChild!,
        h("p", {}, `The service has ${scored.length === 1 ? "only this bundle" : "no scored bundle"} of this asset; compress it again with another byte budget to see the trade-off here.`),
      );
    }
  } catch (exc) {
    plotSection.replaceChildren(plotSection.firstChild!, errorBox(exc, "Could not gather the other bundles"));
  }
}
