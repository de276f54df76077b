// Mouse, wheel, touch and keyboard control of an OrbitCamera on a canvas. Every change calls ``changed`` (the
// preview then starts a new progressive render, abandoning the one in progress).

import type { OrbitCamera } from "./camera";

/** What each key does; shown by the preview under the canvas, so it stays the one list. */
export const KEY_HELP: Array<[string, string]> = [
  ["Arrow keys", "orbit"],
  ["Shift + arrow keys", "pan"],
  ["+ / -", "zoom in / out"],
  ["0", "reset the view"],
];

const ORBIT_STEP = Math.PI / 24; // 7.5 degrees per key press
const PAN_STEP = 0.05; // of the view's height
const ZOOM_STEP = 1.15;

/** Attach the controls; returns a function that detaches them. */
export function attachOrbitControls(canvas: HTMLCanvasElement, camera: OrbitCamera, changed: () => void): () => void {
  let drag: { x: number; y: number; pan: boolean; pointer: number } | null = null;

  const onPointerDown = (e: PointerEvent) => {
    canvas.focus();
    canvas.setPointerCapture(e.pointerId);
    drag = { x: e.clientX, y: e.clientY, pan: e.button === 2 || e.shiftKey, pointer: e.pointerId };
    e.preventDefault();
  };
  const onPointerMove = (e: PointerEvent) => {
    if (!drag || e.pointerId !== drag.pointer) return;
    const rect = canvas.getBoundingClientRect();
    const dx = (e.clientX - drag.x) / Math.max(1, rect.height);
    const dy = (e.clientY - drag.y) / Math.max(1, rect.height);
    drag.x = e.clientX;
    drag.y = e.clientY;
    if (drag.pan) camera.pan(dx, dy);
    else camera.orbit(-dx * Math.PI, dy * Math.PI);
    changed();
  };
  const onPointerUp = (e: PointerEvent) => {
    if (drag && e.pointerId === drag.pointer) drag = null;
  };
  const onWheel = (e: WheelEvent) => {
    e.preventDefault();
    camera.zoom(e.deltaY > 0 ? ZOOM_STEP : 1 / ZOOM_STEP);
    changed();
  };
  const onKey = (e: KeyboardEvent) => {
    const pan = e.shiftKey;
    switch (e.key) {
      case "ArrowLeft":
        if (pan) camera.pan(-PAN_STEP, 0);
        else camera.orbit(ORBIT_STEP, 0);
        break;
      case "ArrowRight":
        if (pan) camera.pan(PAN_STEP, 0);
        else camera.orbit(-ORBIT_STEP, 0);
        break;
      case "ArrowUp":
        if (pan) camera.pan(0, -PAN_STEP);
        else camera.orbit(0, ORBIT_STEP);
        break;
      case "ArrowDown":
        if (pan) camera.pan(0, PAN_STEP);
        else camera.orbit(0, -ORBIT_STEP);
        break;
      case "+":
      case "=":
        camera.zoom(1 / ZOOM_STEP);
        break;
      case "-":
      case "_":
        camera.zoom(ZOOM_STEP);
        break;
      case "0":
        camera.reset();
        break;
      default:
        return; // leave every other key (Tab included) to the page
    }
    e.preventDefault();
    changed();
  };
  const onContextMenu = (e: Event) => e.preventDefault(); // right-drag pans

  canvas.addEventListener("pointerdown", onPointerDown);
  canvas.addEventListener("pointermove", onPointerMove);
  canvas.addEventListener("pointerup", onPointerUp);
  canvas.addEventListener("pointercancel", onPointerUp);
  canvas.addEventListener("wheel", onWheel, { passive: false });
  canvas.addEventListener("keydown", onKey);
  canvas.addEventListener("contextmenu", onContextMenu);
  return () => {
    canvas.removeEventListener("pointerdown", onPointerDown);
    canvas.removeEventListener("pointermove", onPointerMove);
    canvas.removeEventListener("pointerup", onPointerUp);
    canvas.removeEventListener("pointercancel", onPointerUp);
    canvas.removeEventListener("wheel", onWheel);
    canvas.removeEventListener("keydown", onKey);
    canvas.removeEventListener("contextmenu", onContextMenu);
  };
}
