// One job: its fields, its live event stream (events.ts: fetch + Last-Event-ID), cancel and delete behind a
// confirmation, and downloads of the bundle and of the report (metrics.json and its images, zipped here).

import { zipSync } from "fflate";
import { api, stageWord, type JobEvent } from "../api";
import { announce, clear, formatBytes, formatNumber, formatTime, h, saveBlob } from "../dom";
import { followEvents } from "../events";
import { ratioText } from "./report";
import { confirmDialog, errorBox, jobTitle, progressCell, stateBadge } from "../ui";

const MAX_LOGGED = 400;

function eventWord(type: string): string {
  return type.replace(/^EVENT_/, "").toLowerCase();
}

function describe(event: JobEvent): string {
  const p = event.progress;
  if (event.type === "EVENT_PROGRESS" && p) {
    const losses = Object.entries(p.losses ?? {})
      .map(([k, v]) => `${k} ${formatNumber(v, 4)}`)
      .join(", ");
    return `step ${p.step ?? 0}/${p.total_steps ?? 0}${losses ? ` · ${losses}` : ""}`;
  }
  if (event.error?.code) return `${event.error.code}: ${event.error.message ?? ""}`;
  return event.message || stageWord(event.stage);
}

export async function renderJob(main: HTMLElement, id: string, scope: AbortSignal): Promise<void> {
  let job = await api.job(id);
  const heading = h("h1", {});
  const facts = h("dl", { class: "facts" });
  const actions = h("div", { class: "actions", role: "group", "aria-label": "Job actions" });
  const feedback = h("div", { "aria-live": "polite" });
  const live = h("p", { class: "stream-status" }, "Connecting to the event stream…");
  const log = h("ol", { class: "events", "aria-label": "Events, oldest first" });
  main.append(
    h("p", { class: "crumbs" }, h("a", { href: "#/jobs" }, "Jobs"), " / ", h("span", { class: "mono" }, id)),
    heading,
    actions,
    feedback,
    h("section", { "aria-labelledby": "facts-title" }, h("h2", { id: "facts-title" }, "Details"), facts),
    h("section", { "aria-labelledby": "events-title" }, h("h2", { id: "events-title" }, "Events"), live, log),
  );

  const fact = (term: string, ...value: (Node | string)[]) => [h("dt", {}, term), h("dd", {}, ...value)];
  const show = () => {
    document.title = `${jobTitle(job)} · nbvh console`;
    heading.replaceChildren(jobTitle(job), " ", stateBadge(job.state));
    const spec = job.spec ?? {};
    const labels = Object.entries(spec.labels ?? {}).map(([k, v]) => `${k}=${v}`).join(" ");
    facts.replaceChildren(
      ...fact("State", stateBadge(job.state)),
      ...fact("Stage", stageWord(job.stage)),
      ...fact("Progress", progressCell(job)),
      ...fact("Status", job.message || "—"),
      ...(job.error?.code ? fact("Error", h("code", {}, job.error.code), ` ${job.error.message ?? ""}`) : []),
      ...fact("Asset", `${job.asset_filename ?? "—"} (${formatBytes(job.asset_size)})`),
      ...fact("Preset", spec.preset || "fast (default)"),
      ...fact("Byte budget", spec.max_bytes ? formatBytes(spec.max_bytes) : "none"),
      ...fact("Target FLIP", spec.target_flip ? String(spec.target_flip) : "none"),
      ...fact("Labels", labels || "—"),
      ...(job.bundle?.size
        ? fact(
            "Bundle",
            `${formatBytes(job.bundle.size)}, ${ratioText(Number(job.bundle.original_bytes ?? 0), Number(job.bundle.size))} than the original` +
              (job.cached ? " (from an earlier identical job)" : ""),
          )
        : []),
      ...fact("Created", formatTime(job.create_time)),
      ...fact("Started", formatTime(job.start_time)),
      ...fact("Ended", formatTime(job.end_time)),
      ...fact("Attempts", String(job.attempts ?? 0)),
    );
    // The buttons are rebuilt only when the state changes: a progress event must not take the focus away
    // from the button a keyboard user is on.
    if (actions.dataset.state === `${job.state}/${job.done}`) return;
    actions.dataset.state = `${job.state}/${job.done}`;
    const focused = actions.contains(document.activeElement) ? document.activeElement?.textContent : null;
    clear(actions);
    if (job.state === "SUCCEEDED") {
      actions.append(
        h("a", { href: `#/jobs/${id}/report`, class: "button primary" }, "Quality report"),
        ...(job.spec?.dry_run ? [] : [h("button", { type: "button", onclick: () => void download("bundle") }, "Download bundle")]),
        h("button", { type: "button", onclick: () => void download("report") }, "Download report (.zip)"),
      );
    }
    if (!job.done) actions.append(h("button", { type: "button", class: "danger", onclick: () => void cancel() }, "Cancel job"));
    actions.append(h("button", { type: "button", class: "danger", onclick: () => void remove() }, "Delete job"));
    const again = [...actions.querySelectorAll<HTMLElement>("a, button")].find((b) => b.textContent === focused);
    (again ?? (focused ? actions.querySelector<HTMLElement>("a, button") : null))?.focus();
  };

  const fail = (exc: unknown, what: string) => {
    feedback.replaceChildren(errorBox(exc, what));
  };
  const download = async (what: "bundle" | "report") => {
    feedback.replaceChildren(h("p", {}, `Downloading the ${what}…`));
    try {
      if (what === "bundle") {
        const ext = job.bundle?.scene_package ? "zip" : "nbvh";
        saveBlob(await api.blob(`/v1/jobs/${id}/bundle`), `${id}.${ext}`);
      } else {
        const report = await api.report(id);
        const files: Record<string, Uint8Array> = {
          "metrics.json": new TextEncoder().encode(JSON.stringify(report.metrics, null, 2)),
        };
        for (const image of report.images) {
          files[image.name] = new Uint8Array(await (await api.blob(image.url)).arrayBuffer());
        }
        saveBlob(new Blob([zipSync(files, { level: 0 })], { type: "application/zip" }), `${id}-report.zip`);
      }
      feedback.replaceChildren(h("p", {}, `The ${what} is downloaded.`));
    } catch (exc) {
      fail(exc, `Could not download the ${what}`);
    }
  };
  const cancel = async () => {
    if (!(await confirmDialog("Cancel this job?", `${jobTitle(job)} stops now; it cannot be resumed.`, "Cancel job"))) return;
    try {
      job = await api.cancel(id);
      show();
      announce("Job cancelled");
      feedback.replaceChildren(h("p", {}, "The job is cancelled."));
    } catch (exc) {
      fail(exc, "Could not cancel the job");
    }
  };
  const remove = async () => {
    const what = `${jobTitle(job)}, its bundle and its report are deleted for good.`;
    if (!(await confirmDialog("Delete this job?", what, "Delete job"))) return;
    try {
      await api.remove(id);
      announce("Job deleted");
      location.hash = "#/jobs";
    } catch (exc) {
      fail(exc, "Could not delete the job");
    }
  };
  show();

  let refreshing = false;
  void followEvents(
    id,
    {
      onEvent(event) {
        const item = h(
          "li",
          { "data-type": eventWord(event.type) },
          h("span", { class: "seq" }, `#${event.sequence}`),
          " ",
          h("strong", {}, eventWord(event.type)),
          " ",
          describe(event),
          " ",
          h("time", { datetime: event.time ?? "" }, event.time ? new Date(event.time).toLocaleTimeString() : ""),
        );
        log.append(item);
        while (log.children.length > MAX_LOGGED) log.firstElementChild?.remove();
        if (event.state) job.state = event.state;
        if (event.stage) job.stage = event.stage;
        if (event.progress) job.progress = event.progress;
        if (event.message) job.message = event.message;
        if (event.type !== "EVENT_PROGRESS") {
          announce(`Job ${eventWord(event.type)}: ${describe(event)}`);
          // A stage change or the end: the whole record (bundle, times, error) from the API.
          if (!refreshing) {
            refreshing = true;
            api
              .job(id)
              .then((fresh) => {
                if (!scope.aborted) {
                  job = fresh;
                  show();
                }
              })
              .catch(() => undefined)
              .finally(() => (refreshing = false));
          }
        } else {
          show();
        }
      },
      onStatus(status, error) {
        if (status === "live") live.replaceChildren("Live: following the job's events.");
        else if (status === "ended") live.replaceChildren(error ? errorBox(error, "Event stream") : "The job has ended; the stream is closed.");
        else live.replaceChildren("Connection lost; reconnecting from the last event…", error ? errorBox(error) : "");
        live.dataset.status = status;
      },
    },
    scope,
  );
}
