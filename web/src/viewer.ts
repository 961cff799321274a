// The render viewer: an orbit camera driven by the pointer and the wheel, renders asked for by
// debounced latest-wins requests, colour, depth or a keyframe's u_map, snapping to keyframes,
// and the PLY download.

import { create } from "@bufbuild/protobuf";
import { ImageEncoding, RenderOutput, RenderRequestSchema, type RenderResponse } from "./gen/scout/v1/scout_pb";
import type { Scout } from "./api";
import { Orbit, type Pose } from "./camera";
import { finiteRange, heatmap } from "./colormap";
import { LatestOnly } from "./latest";
import { f32le, rgbToRgba } from "./pixels";
import { rows, trackOf, type SessionTrack } from "./store";
import { $, describeError, putValues, setStatus, showError } from "./ui";

type Mode = "rgb" | "depth" | "u_map";

interface RenderParams {
  session: string;
  pose: Pose;
  mode: Mode;
  /** A keyframe's own view instead of `pose` (u_map needs one). */
  keyframe?: number;
  /** The keyframe whose pose `pose` is, when the viewer was snapped to one. */
  at?: number;
}

export class Viewer {
  private orbit: Orbit | undefined;
  private session: string | undefined;
  private mode: Mode = "rgb";
  private snapped: number | undefined;
  private renders = 0;
  private readonly latest = new LatestOnly<RenderParams, RenderResponse>(
    (params, signal) => this.render(params, signal),
    (response, params) => this.show(response, params),
    (error) => this.fail(error),
    120,
  );

  constructor(
    private readonly canvas: HTMLCanvasElement,
    private readonly client: Scout,
  ) {
    let last: [number, number] | undefined;
    let panning = false;
    canvas.addEventListener("contextmenu", (e) => e.preventDefault());
    canvas.addEventListener("pointerdown", (e) => {
      last = [e.clientX, e.clientY];
      panning = e.shiftKey || e.button === 2;
      canvas.setPointerCapture(e.pointerId);
    });
    canvas.addEventListener("pointermove", (e) => {
      if (!last || !this.orbit) {
        return;
      }
      const [dx, dy] = [e.clientX - last[0], e.clientY - last[1]];
      last = [e.clientX, e.clientY];
      if (panning) {
        const metresPerPixel = (this.orbit.distance * 1.5) / canvas.clientWidth;
        this.orbit.pan(-dx * metresPerPixel, -dy * metresPerPixel);
      } else {
        this.orbit.orbit(-dx * 0.005, dy * 0.005);
      }
      this.moved();
    });
    canvas.addEventListener("pointerup", () => (last = undefined));
    canvas.addEventListener(
      "wheel",
      (e) => {
        e.preventDefault();
        this.orbit?.zoom(Math.exp(e.deltaY * 0.001));
        this.moved();
      },
      { passive: false },
    );
    $("viewer-mode").addEventListener("change", (e) => {
      this.mode = (e.target as HTMLSelectElement).value as Mode;
      canvas.dataset.mode = this.mode;
      this.ask(true);
    });
    $("viewer-keyframe").addEventListener("change", (e) => {
      const value = (e.target as HTMLSelectElement).value;
      if (value !== "") {
        this.snap(Number(value));
      }
    });
    $("viewer-latest").addEventListener("click", () => {
      const track = this.session ? trackOf(this.session) : undefined;
      if (track?.lastKeyframe !== undefined) {
        this.snap(track.lastKeyframe);
      }
    });
    $("download-ply").addEventListener("click", () => void this.download());
  }

  /** A new session: start at its latest keyframe. */
  reset(session: string): void {
    this.session = session;
    this.orbit = undefined;
    this.renders = 0;
    this.canvas.dataset.renders = "0";
    this.canvas.dataset.mode = this.mode;
    this.onKeyframe(trackOf(session));
  }

  onKeyframe(track: SessionTrack): void {
    const select = $("viewer-keyframe") as HTMLSelectElement;
    const current = select.value;
    select.replaceChildren(new Option("snap to keyframe…", ""));
    for (const index of [...track.keyframes.keys()].sort((a, b) => a - b)) {
      select.append(new Option(`keyframe ${index}`, String(index)));
    }
    select.value = current;
    if (!this.orbit && track.lastKeyframe !== undefined) {
      this.snap(track.lastKeyframe);
    }
  }

  private snap(index: number): void {
    const pose = this.session ? trackOf(this.session).keyframes.get(index) : undefined;
    if (!pose) {
      return;
    }
    this.orbit = Orbit.fromPose(pose, this.orbit?.distance ?? 1.0);
    this.snapped = index;
    this.ask(true);
  }

  private moved(): void {
    this.snapped = undefined;
    this.ask(false);
  }

  private ask(now: boolean): void {
    if (!this.session || !this.orbit) {
      return;
    }
    const params: RenderParams = { session: this.session, pose: this.orbit.pose(), mode: this.mode, at: this.snapped };
    if (this.mode === "u_map") {
      // MUNet needs a keyframe's features: u_map exists only for keyframe views.
      const track = trackOf(this.session);
      params.keyframe = this.snapped ?? track.lastKeyframe;
      setStatus("viewer-status", `u_map of keyframe ${params.keyframe ?? "–"} (u_map exists only for keyframe views)`);
    }
    if (now) {
      this.latest.issue(params);
    } else {
      this.latest.request(params);
    }
  }

  private async render(params: RenderParams, signal: AbortSignal): Promise<RenderResponse> {
    const row = rows.get(params.session);
    const session = row?.session;
    if (!session?.intrinsics) {
      throw new Error("the session has no camera yet");
    }
    // At most 320 pixels wide: renders stay quick on a CPU mapper.
    const scale = Math.min(1, 320 / session.width);
    const width = Math.max(1, Math.round(session.width * scale));
    const height = Math.max(1, Math.round(session.height * scale));
    const k = session.intrinsics;
    const output = { rgb: RenderOutput.RGB, depth: RenderOutput.DEPTH, u_map: RenderOutput.U_MAP }[params.mode];
    const request = create(RenderRequestSchema, {
      sessionId: params.session,
      worldFromCamera: {
        translation: { x: params.pose.t[0], y: params.pose.t[1], z: params.pose.t[2] },
        rotation: { x: params.pose.q[0], y: params.pose.q[1], z: params.pose.q[2], w: params.pose.q[3] },
      },
      intrinsics: { fx: k.fx * scale, fy: k.fy * scale, cx: (k.cx + 0.5) * scale - 0.5, cy: (k.cy + 0.5) * scale - 0.5 },
      width,
      height,
      outputs: [output],
      encoding: ImageEncoding.RAW,
      keyframe: params.keyframe,
    });
    setStatus("viewer-status", "rendering…");
    return this.client.render(request, { signal });
  }

  private show(response: RenderResponse, params: RenderParams): void {
    const { width, height } = response;
    let rgba: Uint8ClampedArray;
    let note = "";
    if (params.mode === "rgb") {
      rgba = rgbToRgba(response.rgb, width * height);
    } else {
      const values = f32le(params.mode === "depth" ? response.depth : response.uMap);
      if (params.mode === "depth") {
        // Where the map covers nothing the render's depth is 0: no data, not a distance.
        values.forEach((v, i) => (values[i] = v > 0 ? v : NaN));
      }
      const [lo, hi] = finiteRange(values);
      rgba = heatmap(values, lo, hi);
      note = `${params.mode === "depth" ? "depth" : "u_map"} ${lo.toFixed(2)} – ${hi.toFixed(2)}${params.mode === "depth" ? " m" : ""}`;
    }
    putValues(this.canvas, width, height, rgba);
    this.renders++;
    this.canvas.dataset.renders = String(this.renders);
    const where =
      params.keyframe !== undefined
        ? `keyframe ${params.keyframe}'s view`
        : params.at !== undefined
          ? `at keyframe ${params.at}`
          : "free view";
    setStatus("viewer-status", `map version ${response.mapVersion}, ${width}×${height}, ${where}${note ? "; " + note : ""}`);
    showError(undefined);
  }

  private fail(error: unknown): void {
    setStatus("viewer-status", "render failed");
    showError(describeError(error));
  }

  private async download(): Promise<void> {
    if (!this.session) {
      return;
    }
    try {
      setStatus("viewer-status", "exporting the map…");
      const chunks: Uint8Array[] = [];
      for await (const chunk of this.client.exportMap({ sessionId: this.session })) {
        chunks.push(chunk.data);
      }
      const blob = new Blob(chunks as BlobPart[], { type: "application/octet-stream" });
      const link = document.createElement("a");
      link.href = URL.createObjectURL(blob);
      link.download = `scout-${this.session.slice(0, 8)}.ply`;
      document.body.append(link);
      link.click();
      link.remove();
      setTimeout(() => URL.revokeObjectURL(link.href), 10_000);
      setStatus("viewer-status", `PLY exported (${(blob.size / 2 ** 20).toFixed(1)} MiB)`);
    } catch (error) {
      showError(describeError(error));
    }
  }
}
