// The jobs list: state, stage, progress and size, filtered by state and labels (the list_jobs filter terms,
// "state=A,B label.k=v"), a page at a time (page_size, page_token). The filter and page live in the URL
// fragment, so a reload or a shared link shows the same page; the list refreshes itself while a job is active.

import { JOB_STATES, api, stageWord, type Job } from "../api";
import { formatBytes, formatTime, h } from "../dom";
import { errorBox, jobTitle, progressCell, stateBadge } from "../ui";

const PAGE_SIZES = [10, 25, 50, 100];
const REFRESH_MS = 3000;
const IDLE_TICKS = 5;

/** The list_jobs filter for the chosen states and "key=value" labels. */
export function filterOf(states: string[], labels: string): string {
  const terms: string[] = [];
  if (states.length) terms.push(`state=${states.join(",")}`);
  for (const pair of labels.split(/[\s,]+/).filter(Boolean)) {
    const eq = pair.indexOf("=");
    if (eq > 0) terms.push(`label.${pair.slice(0, eq)}=${pair.slice(eq + 1)}`);
  }
  return terms.join(" ");
}

export async function renderJobs(main: HTMLElement, params: URLSearchParams, scope: AbortSignal): Promise<void> {
  document.title = "Jobs · nbvh console";
  const states = (params.get("state") ?? "").split(",").filter((s) => (JOB_STATES as string[]).includes(s));
  const labels = params.get("label") ?? "";
  const pageSize = Number(params.get("size")) || 25;
  // The tokens of the pages before this one, so "Previous page" can go back (the API pages forward only).
  const trail = (params.get("trail") ?? "").split("~").filter(Boolean);
  const pageToken = params.get("page") ?? "";

  const stateBoxes = JOB_STATES.map((s) =>
    h(
      "label",
      { class: "check" },
      h("input", { type: "checkbox", name: "state", value: s, checked: states.includes(s) }),
      ` ${s.toLowerCase()}`,
    ),
  );
  const labelInput = h("input", {
    id: "filter-labels",
    name: "label",
    value: labels,
    placeholder: "shot=sq010 team=env",
    "aria-describedby": "filter-labels-help",
  });
  const sizeSelect = h(
    "select",
    { id: "filter-size", name: "size" },
    ...PAGE_SIZES.map((n) => h("option", { value: n, selected: n === pageSize }, String(n))),
  );
  const form = h(
    "form",
    { class: "filters", role: "search", "aria-label": "Filter jobs" },
    h("fieldset", {}, h("legend", {}, "State"), ...stateBoxes),
    h(
      "div",
      { class: "field" },
      h("label", { for: "filter-labels" }, "Labels"),
      labelInput,
      h("small", { id: "filter-labels-help" }, "key=value, space separated; all must match"),
    ),
    h("div", { class: "field" }, h("label", { for: "filter-size" }, "Per page"), sizeSelect),
    h("button", { type: "submit", class: "primary" }, "Apply filters"),
  );
  form.addEventListener("submit", (e) => {
    e.preventDefault();
    const q = new URLSearchParams();
    const chosen = stateBoxes.map((l) => l.querySelector("input")!).filter((i) => i.checked).map((i) => i.value);
    if (chosen.length) q.set("state", chosen.join(","));
    if (labelInput.value.trim()) q.set("label", labelInput.value.trim());
    q.set("size", sizeSelect.value);
    location.hash = `#/jobs?${q}`;
  });

  // Not a live region: it is redrawn every few seconds, and a screen reader would read the table out each time.
  const region = h("div", { id: "jobs-region", "aria-busy": "true" });
  main.append(
    h("div", { class: "title-row" }, h("h1", {}, "Jobs"), h("a", { href: "#/submit", class: "button primary" }, "Submit a job")),
    form,
    region,
  );

  const filter = filterOf(states, labels);
  const pageLink = (token: string, newTrail: string[]): string => {
    const q = new URLSearchParams(params);
    if (token) q.set("page", token);
    else q.delete("page");
    if (newTrail.length) q.set("trail", newTrail.join("~"));
    else q.delete("trail");
    return `#/jobs?${q}`;
  };

  const load = async (): Promise<boolean> => {
    let page;
    try {
      page = await api.listJobs(filter, pageSize, pageToken);
    } catch (exc) {
      region.replaceChildren(errorBox(exc, "Could not list jobs"));
      region.setAttribute("aria-busy", "false");
      return false;
    }
    if (scope.aborted) return false;
    const jobs = page.jobs ?? [];
    const table = jobs.length
      ? h(
          "table",
          { class: "jobs" },
          h("caption", {}, filter ? `Jobs matching ${filter}` : "All jobs, newest first"),
          h(
            "thead",
            {},
            h(
              "tr",
              {},
              ...["Job", "State", "Stage", "Progress", "Size", "Labels", "Created"].map((c) => h("th", { scope: "col" }, c)),
            ),
          ),
          h("tbody", {}, ...jobs.map(row)),
        )
      : h("p", { class: "empty" }, filter ? "No job matches these filters." : "No jobs yet. ", h("a", { href: "#/submit" }, "Submit one"));
    const nav = h("nav", { class: "pager", "aria-label": "Pages" });
    if (pageToken) {
      nav.append(h("a", { href: pageLink(trail.at(-1) ?? "", trail.slice(0, -1)), rel: "prev" }, "← Previous page"));
    }
    if (page.next_page_token) {
      nav.append(h("a", { href: pageLink(page.next_page_token, [...trail, ...(pageToken ? [pageToken] : [])]), rel: "next" }, "Next page →"));
    }
    // Keep the keyboard focus across a refresh: on the same job's link, or the same pager link.
    const active = document.activeElement as HTMLElement | null;
    const focusedJob = region.contains(active) ? active?.closest("tr")?.dataset.job : undefined;
    const focusedRel = region.contains(active) ? active?.getAttribute("rel") : null;
    region.replaceChildren(table, nav);
    if (focusedJob) region.querySelector<HTMLElement>(`tr[data-job="${focusedJob}"] a`)?.focus();
    else if (focusedRel) region.querySelector<HTMLElement>(`a[rel="${focusedRel}"]`)?.focus();
    region.setAttribute("aria-busy", "false");
    return jobs.some((j) => !j.done);
  };

  // Every 3 s while a listed job is active, every 15 s otherwise (a job submitted elsewhere shows up too).
  let active = await load();
  let idle = 0;
  const tick = async () => {
    if (scope.aborted) return;
    idle = active ? 0 : idle + 1;
    if (document.visibilityState === "visible" && (active || idle % IDLE_TICKS === 0)) active = await load();
    window.setTimeout(tick, REFRESH_MS);
  };
  window.setTimeout(tick, REFRESH_MS);
}

function row(job: Job): HTMLTableRowElement {
  const size = job.bundle?.size ? formatBytes(job.bundle.size) : `${formatBytes(job.asset_size)} upload`;
  const labels = Object.entries(job.spec?.labels ?? {}).map(([k, v]) => `${k}=${v}`).join(" ");
  return h(
    "tr",
    { "data-job": job.id },
    h("th", { scope: "row" }, h("a", { href: `#/jobs/${job.id}` }, jobTitle(job)), h("br", {}), h("small", { class: "mono" }, job.id)),
    h("td", {}, stateBadge(job.state)),
    h("td", {}, stageWord(job.stage)),
    h("td", {}, progressCell(job)),
    h("td", {}, size),
    h("td", {}, labels || "—"),
    h("td", {}, formatTime(job.create_time)),
  );
}
