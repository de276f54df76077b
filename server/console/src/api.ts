// The REST API, as the console calls it: the bearer token from session storage on every request, and errors
// as ApiError carrying the problem+json title, detail and code (server/rest_api.py).

const TOKEN_KEY = "nbvh.console.token";

/** The token, kept in session storage only: it leaves with the tab, and is never put in a URL. */
export const session = {
  token(): string | null {
    return sessionStorage.getItem(TOKEN_KEY);
  },
  signIn(token: string): void {
    sessionStorage.setItem(TOKEN_KEY, token);
  },
  signOut(): void {
    sessionStorage.removeItem(TOKEN_KEY);
  },
};

export class ApiError extends Error {
  constructor(
    readonly status: number,
    readonly title: string,
    readonly detail: string,
    readonly code: string,
  ) {
    super(`${title}: ${detail}`);
  }
}

export function authHeaders(token: string | null = session.token()): Record<string, string> {
  return token ? { Authorization: `Bearer ${token}` } : {};
}

/** The ApiError of a failed response: its problem+json body, or what the status says when it has none. */
export async function problemOf(response: Response): Promise<ApiError> {
  const text = await response.text().catch(() => "");
  return problemFromText(response.status, response.statusText, text);
}

export function problemFromText(status: number, statusText: string, text: string): ApiError {
  try {
    const body = JSON.parse(text) as { title?: string; detail?: string; code?: string };
    if (body && typeof body === "object" && (body.title || body.detail)) {
      return new ApiError(status, body.title ?? statusText, body.detail ?? "", body.code ?? "");
    }
  } catch {
    // not JSON: the HTTP server's own plain-text refusal, or a proxy's page
  }
  return new ApiError(status, statusText || `HTTP ${status}`, text.slice(0, 300) || "no details", "");
}

export async function request(path: string, init: RequestInit = {}, token = session.token()): Promise<Response> {
  let response: Response;
  try {
    response = await fetch(path, { ...init, headers: { ...authHeaders(token), ...(init.headers ?? {}) } });
  } catch (exc) {
    throw new ApiError(0, "Network error", `the server did not answer (${String(exc)})`, "NETWORK");
  }
  if (!response.ok) throw await problemOf(response);
  return response;
}

export async function getJson<T>(path: string, init: RequestInit = {}, token = session.token()): Promise<T> {
  return (await (await request(path, init, token)).json()) as T;
}

// -- the messages, in their proto3 JSON form (proto field names) ------------------------------------------------

export type JobState = "QUEUED" | "RUNNING" | "SUCCEEDED" | "FAILED" | "CANCELLED";
export const JOB_STATES: JobState[] = ["QUEUED", "RUNNING", "SUCCEEDED", "FAILED", "CANCELLED"];

export interface TrainingProgress {
  step?: number;
  total_steps?: number;
  losses?: Record<string, number>;
  nodes?: number;
  lod?: number;
  elapsed_seconds?: number;
  eta_seconds?: number;
}

export interface BundleInfo {
  size?: string;
  sha256?: string;
  original_bytes?: string;
  ratio?: number;
  triangles?: number;
  cut_nodes?: number;
  hit_agreement?: number;
  scene_package?: boolean;
}

export interface JobSpec {
  display_name?: string;
  preset?: string;
  max_bytes?: string;
  target_flip?: number;
  steps?: number;
  labels?: Record<string, string>;
  dry_run?: boolean;
}

export interface Job {
  id: string;
  spec?: JobSpec;
  state: JobState;
  stage?: string;
  done?: boolean;
  tenant?: string;
  asset_filename?: string;
  asset_sha256?: string;
  asset_size?: string;
  create_time?: string;
  start_time?: string;
  end_time?: string;
  progress?: TrainingProgress;
  error?: { code?: string; message?: string };
  bundle?: BundleInfo;
  attempts?: number;
  cached?: boolean;
  message?: string;
}

export interface JobEvent {
  job_id: string;
  sequence: string;
  time?: string;
  type: string;
  stage?: string;
  state?: JobState;
  progress?: TrainingProgress;
  message?: string;
  error?: { code?: string; message?: string };
}

export interface ListJobsResponse {
  jobs?: Job[];
  next_page_token?: string;
}

export interface Report {
  job_id: string;
  metrics: Record<string, unknown>;
  images: { name: string; media_type: string; url: string }[];
}

export interface Whoami {
  tenant: string;
  open_mode: boolean;
}

export const api = {
  whoami: (token?: string | null) => getJson<Whoami>("/v1/whoami", {}, token === undefined ? session.token() : token),
  listJobs(filter: string, pageSize: number, pageToken: string): Promise<ListJobsResponse> {
    const q = new URLSearchParams();
    if (filter) q.set("filter", filter);
    if (pageSize) q.set("page_size", String(pageSize));
    if (pageToken) q.set("page_token", pageToken);
    return getJson<ListJobsResponse>(`/v1/jobs?${q}`);
  },
  job: (id: string) => getJson<Job>(`/v1/jobs/${encodeURIComponent(id)}`),
  cancel: (id: string) => getJson<Job>(`/v1/jobs/${encodeURIComponent(id)}:cancel`, { method: "POST" }),
  remove: (id: string) => getJson<{ id: string }>(`/v1/jobs/${encodeURIComponent(id)}`, { method: "DELETE" }),
  report: (id: string) => getJson<Report>(`/v1/jobs/${encodeURIComponent(id)}/report`),
  async blob(path: string): Promise<Blob> {
    return (await request(path)).blob();
  },
};

export function stageWord(stage: string | undefined): string {
  return (stage ?? "").replace(/^STAGE_/, "").replace(/_/g, " ").toLowerCase() || "—";
}
