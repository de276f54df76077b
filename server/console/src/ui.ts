// Pieces the pages share: the problem box, the state badge (a word and a symbol, so it reads without colour),
// the progress cell and the confirmation dialog.

import { ApiError, stageWord, type Job, type JobState } from "./api";
import { h } from "./dom";

/** A problem+json error as the page shows it: its title, its detail and its code. */
export function errorBox(error: unknown, context = ""): HTMLElement {
  const e =
    error instanceof ApiError ? error : new ApiError(0, "Unexpected error", String(error), "");
  return h(
    "div",
    { class: "problem", role: "alert" },
    h("p", {}, h("strong", {}, context ? `${context}: ${e.title}` : e.title), e.status ? ` (HTTP ${e.status})` : ""),
    h("p", {}, e.detail),
    e.code ? h("p", { class: "code" }, "Code: ", h("code", {}, e.code)) : null,
  );
}

const SYMBOLS: Record<JobState, string> = {
  QUEUED: "◷",
  RUNNING: "▶",
  SUCCEEDED: "✓",
  FAILED: "✗",
  CANCELLED: "⊘",
};

export function stateBadge(state: JobState): HTMLElement {
  return h(
    "span",
    { class: `state state-${state.toLowerCase()}`, "data-state": state },
    h("span", { "aria-hidden": "true" }, SYMBOLS[state] ?? "?"),
    " ",
    state.toLowerCase(),
  );
}

export function progressCell(job: Job): HTMLElement {
  const step = job.progress?.step ?? 0;
  const total = job.progress?.total_steps ?? 0;
  if (job.state === "SUCCEEDED") return h("span", {}, "complete");
  if (!total) return h("span", {}, stageWord(job.stage));
  const pct = Math.round((100 * step) / total);
  return h(
    "span",
    { class: "progress" },
    h("progress", { max: total, value: step, "aria-label": `step ${step} of ${total}` }),
    ` ${pct}% (${step}/${total})`,
  );
}

export function jobTitle(job: Job): string {
  return job.spec?.display_name || job.asset_filename || job.id;
}

/** Asks ``question`` in a modal dialog; resolves true when ``confirmLabel`` was chosen. The safe choice (Keep)
 * has the focus, and Escape is a no. */
export function confirmDialog(question: string, detail: string, confirmLabel: string): Promise<boolean> {
  return new Promise((resolve) => {
    const keep = h("button", { type: "button", value: "no", class: "primary" }, "Keep");
    const go = h("button", { type: "button", value: "yes", class: "danger" }, confirmLabel);
    const dialog = h(
      "dialog",
      { "aria-labelledby": "confirm-title", "aria-describedby": "confirm-detail", class: "confirm" },
      h("h2", { id: "confirm-title" }, question),
      h("p", { id: "confirm-detail" }, detail),
      h("div", { class: "actions" }, keep, go),
    );
    const finish = (answer: boolean) => {
      dialog.close();
      dialog.remove();
      resolve(answer);
    };
    keep.addEventListener("click", () => finish(false));
    go.addEventListener("click", () => finish(true));
    dialog.addEventListener("cancel", (e) => {
      e.preventDefault();
      finish(false);
    });
    document.body.appendChild(dialog);
    dialog.showModal();
    keep.focus();
  });
}
