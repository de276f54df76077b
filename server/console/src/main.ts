// The console's shell: sign-in, the tenant line, sign-out, and the routes (in the URL fragment, so /ui serves
// one page and reloading any view works): #/jobs, #/jobs/<id>, #/jobs/<id>/report, #/submit.

import "./style.css";
import { ApiError, api, session } from "./api";
import { announce, clear, h } from "./dom";
import { errorBox } from "./ui";
import { renderJob } from "./pages/job";
import { renderJobs } from "./pages/jobs";
import { renderReport } from "./pages/report";
import { renderSubmit } from "./pages/submit";

const main = document.getElementById("main") as HTMLElement;
let tenant: string | null = null;
/** Aborted when the page changes: the old page's streams and timers stop. */
let pageScope = new AbortController();

export function navigate(hash: string): void {
  if (location.hash === hash) void route();
  else location.hash = hash;
}

function showSignedIn(name: string | null, openMode = false): void {
  tenant = name;
  const nav = document.getElementById("nav")!;
  const who = document.getElementById("who")!;
  nav.hidden = who.hidden = name === null;
  document.getElementById("tenant")!.textContent = name === null ? "" : openMode ? `${name} (open server)` : name;
}

function signInPage(error?: unknown): void {
  document.title = "Sign in · nbvh console";
  const input = h("input", {
    id: "token",
    name: "token",
    type: "password",
    autocomplete: "off",
    spellcheck: "false",
    "aria-describedby": "token-help",
    placeholder: "nbvh_…",
  });
  const status = h("div", { "aria-live": "polite" });
  if (error) status.appendChild(errorBox(error, "Sign-in failed"));
  const form = h(
    "form",
    { class: "card signin", "aria-labelledby": "signin-title" },
    h("h1", { id: "signin-title" }, "Sign in"),
    h("label", { for: "token" }, "API token"),
    input,
    h(
      "p",
      { id: "token-help", class: "help" },
      "A token from `nbvh-server token create --tenant NAME`. It is kept in this tab's session storage only, " +
        "and is forgotten when the tab closes or you sign out. Leave it empty on a server that has no tokens.",
    ),
    h("button", { type: "submit", class: "primary" }, "Sign in"),
    status,
  );
  form.addEventListener("submit", async (e) => {
    e.preventDefault();
    clear(status);
    const token = input.value.trim();
    try {
      const me = await api.whoami(token || null);
      if (token) session.signIn(token);
      else session.signOut();
      showSignedIn(me.tenant, me.open_mode);
      announce(`Signed in as tenant ${me.tenant}`);
      navigate(location.hash && !location.hash.startsWith("#/signin") ? location.hash : "#/jobs");
    } catch (exc) {
      status.appendChild(errorBox(exc, "Sign-in failed"));
      input.focus();
    }
  });
  clear(main);
  main.appendChild(form);
  input.focus();
}

async function ensureSignedIn(): Promise<boolean> {
  if (tenant !== null) return true;
  try {
    const me = await api.whoami();
    showSignedIn(me.tenant, me.open_mode);
    return true;
  } catch (exc) {
    showSignedIn(null);
    if (exc instanceof ApiError && exc.status === 401 && !session.token()) signInPage();
    else signInPage(exc);
    return false;
  }
}

async function route(): Promise<void> {
  pageScope.abort();
  pageScope = new AbortController();
  const scope = pageScope.signal;
  const path = location.hash.replace(/^#/, "") || "/jobs";
  const [route, query = ""] = path.split("?", 2);
  if (route === "/signin" || !(await ensureSignedIn())) {
    if (route === "/signin") signInPage();
    return;
  }
  for (const link of document.querySelectorAll<HTMLAnchorElement>("[data-nav]")) {
    const current = route.startsWith(`/${link.dataset.nav}`);
    if (current) link.setAttribute("aria-current", "page");
    else link.removeAttribute("aria-current");
  }
  clear(main);
  const params = new URLSearchParams(query);
  let m: RegExpMatchArray | null;
  try {
    if (route === "/jobs") await renderJobs(main, params, scope);
    else if (route === "/submit") await renderSubmit(main, scope);
    else if ((m = route.match(/^\/jobs\/([0-9a-f]{1,64})\/report$/))) await renderReport(main, m[1], params, scope);
    else if ((m = route.match(/^\/jobs\/([0-9a-f]{1,64})$/))) await renderJob(main, m[1], scope);
    else {
      document.title = "Not found · nbvh console";
      main.appendChild(h("h1", {}, "Not found"));
      main.appendChild(h("p", {}, "No page at ", h("code", {}, location.hash), ". ", h("a", { href: "#/jobs" }, "Jobs")));
    }
  } catch (exc) {
    if (scope.aborted) return;
    if (exc instanceof ApiError && exc.status === 401) {
      session.signOut();
      showSignedIn(null);
      signInPage(exc);
      return;
    }
    clear(main);
    main.appendChild(h("h1", {}, "Something went wrong"));
    main.appendChild(errorBox(exc));
  }
  if (!scope.aborted) main.focus({ preventScroll: false });
}

document.getElementById("sign-out")!.addEventListener("click", () => {
  session.signOut();
  showSignedIn(null);
  announce("Signed out");
  location.hash = "#/signin";
});
window.addEventListener("hashchange", () => void route());
void route();
