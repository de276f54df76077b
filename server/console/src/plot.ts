// FLIP against bundle bytes for the bundles of one asset, as an inline SVG scatter (log-scaled bytes), with the
// same numbers in a table beside it: the plot is for the eye, the table for everyone (and for screen readers).

import { formatBytes, formatNumber, h, svg } from "./dom";

export interface PlotPoint {
  id: string;
  label: string;
  bytes: number;
  flip: number;
  current: boolean;
}

const W = 520;
const H = 300;
const PAD = { left: 64, right: 40, top: 16, bottom: 48 };

function ticks(lo: number, hi: number, count: number): number[] {
  if (hi <= lo) return [lo];
  return Array.from({ length: count + 1 }, (_, i) => lo + ((hi - lo) * i) / count);
}

export function flipBytesPlot(points: PlotPoint[]): HTMLElement {
  const sorted = [...points].sort((a, b) => a.bytes - b.bytes);
  const lx = sorted.map((p) => Math.log2(p.bytes));
  let [x0, x1] = [Math.min(...lx), Math.max(...lx)];
  if (x1 - x0 < 1) [x0, x1] = [x0 - 0.5, x1 + 0.5];
  const fmax = Math.max(...sorted.map((p) => p.flip)) * 1.15 || 1;
  const sx = (b: number) => PAD.left + ((Math.log2(b) - x0) / (x1 - x0)) * (W - PAD.left - PAD.right);
  const sy = (f: number) => H - PAD.bottom - (f / fmax) * (H - PAD.top - PAD.bottom);

  const chart = svg("svg", { viewBox: `0 0 ${W} ${H}`, role: "img", "aria-labelledby": "plot-desc", class: "plot" });
  chart.append(svg("desc", { id: "plot-desc" }, `Mean FLIP against bundle size for ${sorted.length} bundles of this asset; the table below holds the same numbers.`));
  // Axes and grid.
  for (const f of ticks(0, fmax, 4)) {
    chart.append(svg("line", { x1: PAD.left, x2: W - PAD.right, y1: sy(f), y2: sy(f), class: "grid" }));
    chart.append(svg("text", { x: PAD.left - 6, y: sy(f) + 4, "text-anchor": "end" }, f.toFixed(3)));
  }
  for (const l of ticks(x0, x1, 4)) {
    const b = 2 ** l;
    chart.append(svg("line", { x1: sx(b), x2: sx(b), y1: PAD.top, y2: H - PAD.bottom, class: "grid" }));
    chart.append(svg("text", { x: sx(b), y: H - PAD.bottom + 16, "text-anchor": "middle" }, formatBytes(b)));
  }
  chart.append(svg("text", { x: (W + PAD.left) / 2, y: H - 8, "text-anchor": "middle", class: "axis-title" }, "bundle size (log scale)"));
  chart.append(svg("text", { x: 14, y: (H - PAD.bottom) / 2, transform: `rotate(-90 14 ${(H - PAD.bottom) / 2})`, "text-anchor": "middle", class: "axis-title" }, "mean FLIP (lower is better)"));
  chart.append(svg("polyline", { points: sorted.map((p) => `${sx(p.bytes)},${sy(p.flip)}`).join(" "), class: "trend" }));
  for (const p of sorted) {
    const x = sx(p.bytes);
    const y = sy(p.flip);
    // This job is a square, the others circles: told apart by shape, not only by colour.
    const mark = p.current
      ? svg("rect", { x: x - 6, y: y - 6, width: 12, height: 12, class: "point current" })
      : svg("circle", { cx: x, cy: y, r: 5, class: "point" });
    mark.append(svg("title", {}, `${p.label}: ${formatBytes(p.bytes)}, FLIP ${p.flip.toFixed(4)}`));
    chart.append(mark);
  }
  const table = h(
    "table",
    { class: "plot-table" },
    h("caption", {}, "Bundles of this asset"),
    h("thead", {}, h("tr", {}, ...["Job", "Bundle size", "Mean FLIP"].map((c) => h("th", { scope: "col" }, c)))),
    h(
      "tbody",
      {},
      ...sorted.map((p) =>
        h(
          "tr",
          { class: p.current ? "current" : "" },
          h("th", { scope: "row" }, p.current ? h("span", {}, p.label, " (this job, ■)") : h("a", { href: `#/jobs/${p.id}/report` }, p.label)),
          h("td", {}, formatBytes(p.bytes), ` (${formatNumber(p.bytes, 0)})`),
          h("td", {}, p.flip.toFixed(4)),
        ),
      ),
    ),
  );
  return h("figure", { class: "plot-figure" }, chart, h("figcaption", {}, "■ this job, ● other bundles of the same asset bytes"), table);
}
