// A job's server-sent events over fetch(), not EventSource: EventSource cannot send the Authorization header,
// and the token must not go in the URL. The stream is parsed as the SSE format says (fields up to a blank line,
// "id:", "event:", "data:"); a dropped connection is opened again with Last-Event-ID set to the last id seen, so
// the server replays only what was missed (server/rest_api.py, events). The stream ends when the job does.

import { ApiError, authHeaders, problemOf, type JobEvent } from "./api";

export interface SseMessage {
  id: string;
  event: string;
  data: string;
}

/** Splits an SSE byte stream into messages; feed it text as it arrives. */
export class SseParser {
  private buffer = "";
  private id = "";
  private event = "";
  private data: string[] = [];

  push(text: string): SseMessage[] {
    this.buffer += text;
    const out: SseMessage[] = [];
    let newline: number;
    while ((newline = this.buffer.search(/\r\n|\r|\n/)) >= 0) {
      const line = this.buffer.slice(0, newline);
      const width = this.buffer.startsWith("\r\n", newline) ? 2 : 1;
      this.buffer = this.buffer.slice(newline + width);
      if (line === "") {
        if (this.data.length) out.push({ id: this.id, event: this.event || "message", data: this.data.join("\n") });
        this.event = "";
        this.data = [];
        continue;
      }
      if (line.startsWith(":")) continue; // a comment (keep-alive)
      const colon = line.indexOf(":");
      const field = colon < 0 ? line : line.slice(0, colon);
      let value = colon < 0 ? "" : line.slice(colon + 1);
      if (value.startsWith(" ")) value = value.slice(1);
      if (field === "id") this.id = value;
      else if (field === "event") this.event = value;
      else if (field === "data") this.data.push(value);
    }
    return out;
  }
}

export interface FollowHandlers {
  onEvent(event: JobEvent): void;
  /** The connection state, for the page to show: "live", "reconnecting" (with the error), "ended". */
  onStatus(status: "live" | "reconnecting" | "ended", error?: ApiError): void;
}

const TERMINAL = new Set(["EVENT_DONE", "EVENT_FAILED", "EVENT_CANCELLED"]);

/** Follows job ``id``'s events until it ends or ``signal`` aborts. Reconnects after a network error (1 s, then
 * doubling to 16 s) from the last event id; a refusal (404, 401) ends it with the problem. */
export async function followEvents(id: string, handlers: FollowHandlers, signal: AbortSignal): Promise<void> {
  let lastId = "";
  let delay = 1000;
  while (!signal.aborted) {
    let ended = false;
    try {
      const headers: Record<string, string> = { ...authHeaders(), Accept: "text/event-stream" };
      if (lastId) headers["Last-Event-ID"] = lastId;
      const response = await fetch(`/v1/jobs/${encodeURIComponent(id)}/events`, { headers, signal, cache: "no-store" });
      if (!response.ok) {
        const problem = await problemOf(response);
        if (response.status < 500 && response.status !== 429) {
          handlers.onStatus("ended", problem);
          return;
        }
        throw problem;
      }
      handlers.onStatus("live");
      delay = 1000;
      const reader = response.body!.pipeThrough(new TextDecoderStream()).getReader();
      const parser = new SseParser();
      for (;;) {
        const { value, done } = await reader.read();
        if (done) break;
        for (const message of parser.push(value)) {
          if (message.id) lastId = message.id;
          const event = JSON.parse(message.data) as JobEvent;
          handlers.onEvent(event);
          if (TERMINAL.has(event.type)) ended = true;
        }
      }
      if (ended) {
        handlers.onStatus("ended");
        return;
      }
      // The server closed the stream without a final event (a restart, a proxy's timeout): follow on.
    } catch (exc) {
      if (signal.aborted) return;
      const error = exc instanceof ApiError ? exc : new ApiError(0, "Connection lost", String(exc), "NETWORK");
      handlers.onStatus("reconnecting", error);
    }
    await new Promise((resolve) => window.setTimeout(resolve, delay));
    delay = Math.min(delay * 2, 16_000);
  }
}
