// Scout's page: live sessions (WatchSession), a session view (uncertainty heat maps, the
// trajectory top-down and in 3-D with keyframe frusta) and a render viewer for sessions that map
// (orbit, pan, zoom; colour, depth or u_map; snap to keyframes; PLY download).

import { ConnectError, Code } from "@connectrpc/connect";
import { create } from "@bufbuild/protobuf";
import {
  ImageEncoding,
  MapEncoding,
  PipelineProfile,
  RenderOutput,
  RenderRequestSchema,
  SessionState,
  TrackingState,
  type PixelMap,
  type Pose as ProtoPose,
  type RenderResponse,
  type Session,
  type TrackUpdate,
} from "./gen/scout/v1/scout_pb";
import { savedToken, saveToken, scoutClient } from "./api";
import { Orbit, mulVec, quatToMat, type Pose, type Vec3 } from "./camera";
import { finiteRange, heatmap } from "./colormap";
import { LatestOnly } from "./latest";
import { f16le, f32le, png8ToU, rgbToRgba } from "./pixels";

// ---------------------------------------------------------------------------------------------
// State

interface SessionRow {
  session: Session;
  /** Frame arrival times (ms) of the last few seconds, for frames/s. */
  arrivals: number[];
  latencyMs?: number;
  computeMs?: number;
}

interface Point {
  sequence: bigint;
  pose: Pose;
  keyframe: boolean;
}

interface SessionTrack {
  points: Point[];
  /** Keyframe poses by keyframe index. */
  keyframes: Map<number, Pose>;
  lastKeyframe?: number;
  uTrack?: PixelMap;
  uMap?: PixelMap;
  /** The newest keyframe's input colour (PNG), as the watch stream sends it. */
  keyframeColor?: Uint8Array;
}

const client = scoutClient(window.location.origin, () => token);
let token = savedToken();
const rows = new Map<string, SessionRow>();
const tracks = new Map<string, SessionTrack>();
let selected: string | undefined;

const $ = <T extends HTMLElement>(id: string) => document.getElementById(id) as T;

// ---------------------------------------------------------------------------------------------
// Messages

function describeError(error: unknown): string {
  if (error instanceof ConnectError) {
    switch (error.code) {
      case Code.Unauthenticated:
        return `The server wants a token: enter it above. (${error.rawMessage})`;
      case Code.PermissionDenied:
        return `The token is not allowed to do this. (${error.rawMessage})`;
      case Code.Unavailable:
        return `The server is not reachable; retrying. (${error.rawMessage})`;
      default:
        return `${Code[error.code]}: ${error.rawMessage}`;
    }
  }
  return error instanceof Error ? error.message : String(error);
}

function showError(text: string | undefined): void {
  const banner = $("error");
  banner.textContent = text ?? "";
  banner.hidden = !text;
}

function setStatus(id: string, text: string): void {
  $(id).textContent = text;
}

// ---------------------------------------------------------------------------------------------
// Sessions

function poseOf(pose: ProtoPose | undefined): Pose | undefined {
  if (!pose?.translation || !pose.rotation) {
    return undefined;
  }
  const { translation: t, rotation: q } = pose;
  return { t: [t.x, t.y, t.z], q: [q.x, q.y, q.z, q.w] };
}

function trackOf(id: string): SessionTrack {
  let track = tracks.get(id);
  if (!track) {
    track = { points: [], keyframes: new Map() };
    tracks.set(id, track);
  }
  return track;
}

function profileName(session: Session): string {
  switch (session.pipeline?.profile) {
    case PipelineProfile.SCOUT:
      return "scout";
    case PipelineProfile.FAST:
      return "fast";
    default:
      return "?";
  }
}

function trackingName(state: TrackingState): string {
  switch (state) {
    case TrackingState.OK:
      return "ok";
    case TrackingState.LOST:
      return "lost";
    case TrackingState.RELOCALIZED:
      return "relocalised";
    default:
      return "–";
  }
}

function stateName(state: SessionState): string {
  switch (state) {
    case SessionState.ACTIVE:
      return "active";
    case SessionState.CLOSING:
      return "closing";
    case SessionState.CLOSED:
      return "closed";
    default:
      return "?";
  }
}

function fps(row: SessionRow): number {
  const now = performance.now();
  row.arrivals = row.arrivals.filter((t) => now - t < 5000);
  if (row.arrivals.length < 2) {
    return 0;
  }
  return ((row.arrivals.length - 1) * 1000) / (row.arrivals[row.arrivals.length - 1] - row.arrivals[0]);
}

const fmt = (v: number | undefined, digits = 1) => (v === undefined ? "–" : v.toFixed(digits));

function renderSessions(): void {
  const body = $("sessions").querySelector("tbody") as HTMLTableSectionElement;
  body.replaceChildren();
  for (const [id, row] of rows) {
    const s = row.session;
    const tr = document.createElement("tr");
    tr.dataset.sessionId = id;
    tr.className = id === selected ? "selected" : "";
    const cells: [string, string][] = [
      ["name", s.name || id.slice(0, 8)],
      ["state", stateName(s.state)],
      ["profile", profileName(s)],
      ["frames", String(s.framesTracked)],
      ["keyframes", String(s.keyframes)],
      ["fps", fmt(fps(row))],
      ["latency", fmt(row.latencyMs)],
      ["compute", fmt(row.computeMs)],
      ["tracking", trackingName(s.tracking)],
      ["memory", `${(Number(s.reservedMemoryBytes) / 2 ** 20).toFixed(0)} MiB`],
    ];
    for (const [name, text] of cells) {
      const td = document.createElement("td");
      td.className = name;
      td.dataset.label = name;
      td.textContent = text;
      tr.append(td);
    }
    tr.addEventListener("click", () => select(id));
    body.append(tr);
  }
  $("no-sessions").hidden = rows.size > 0;
}

function upsertSession(session: Session): void {
  const row = rows.get(session.id);
  if (row) {
    row.session = session;
  } else {
    rows.set(session.id, { session, arrivals: [] });
  }
}

function onFrame(id: string, update: TrackUpdate, keyframeColor: Uint8Array): void {
  const row = rows.get(id);
  if (row) {
    row.session.framesTracked += 1n;
    if (update.isKeyframe) {
      row.session.keyframes += 1n;
    }
    row.session.tracking = update.tracking;
    row.arrivals.push(performance.now());
    row.latencyMs = update.stats?.latencyMs;
    row.computeMs = update.stats?.computeMs;
  }
  const track = trackOf(id);
  const pose = poseOf(update.worldFromCamera);
  if (pose) {
    track.points.push({ sequence: update.sequence, pose, keyframe: update.isKeyframe });
    if (update.isKeyframe) {
      track.keyframes.set(update.keyframeIndex, pose);
      track.lastKeyframe = update.keyframeIndex;
    }
  }
  if (update.uTrack) {
    track.uTrack = update.uTrack;
  }
  if (update.uMap) {
    track.uMap = update.uMap;
  }
  if (keyframeColor.length > 0) {
    track.keyframeColor = keyframeColor;
  }
  if (id === selected) {
    scheduleSessionView(update.isKeyframe);
  }
}

/** Watches every session of the caller, reconnecting with a growing pause after errors. */
async function watch(): Promise<void> {
  let pause = 500;
  for (;;) {
    try {
      const listed = await client.listSessions({});
      for (const session of listed.sessions) {
        upsertSession(session);
      }
      renderSessions();
      setStatus("connection", "live");
      showError(undefined);
      for await (const event of client.watchSession({ sessionId: "" })) {
        pause = 500;
        switch (event.kind.case) {
          case "created":
            if (event.kind.value.session) {
              upsertSession(event.kind.value.session);
            }
            break;
          case "frameTracked":
            if (event.kind.value.update) {
              onFrame(event.sessionId, event.kind.value.update, event.kind.value.keyframeColorPng);
            }
            break;
          case "closed":
            if (event.kind.value.session) {
              upsertSession(event.kind.value.session);
            }
            break;
        }
        scheduleSessionsTable();
      }
    } catch (error) {
      setStatus("connection", "reconnecting");
      showError(describeError(error));
    }
    await new Promise((resolve) => setTimeout(resolve, pause));
    pause = Math.min(10_000, pause * 2);
  }
}

let tablePending = false;
function scheduleSessionsTable(): void {
  if (!tablePending) {
    tablePending = true;
    requestAnimationFrame(() => {
      tablePending = false;
      renderSessions();
    });
  }
}

// ---------------------------------------------------------------------------------------------
// Session view

async function select(id: string): Promise<void> {
  selected = id;
  renderSessions();
  const row = rows.get(id);
  $("session-panel").hidden = false;
  $("session-title").textContent = row?.session.name || id;
  $("session-pipeline").textContent = row?.session.pipelineDescription ?? "";
  try {
    const trajectory = await client.getTrajectory({ sessionId: id, keyframesOnly: false });
    const track = trackOf(id);
    const known = new Set(track.points.map((p) => p.sequence));
    const history: Point[] = [];
    let keyframeIndex = 0;
    for (const point of trajectory.points) {
      const pose = poseOf(point.worldFromCamera);
      if (point.isKeyframe) {
        if (pose && !track.keyframes.has(keyframeIndex)) {
          track.keyframes.set(keyframeIndex, pose);
        }
        track.lastKeyframe = Math.max(track.lastKeyframe ?? 0, keyframeIndex);
        keyframeIndex++;
      }
      if (pose && !known.has(point.sequence)) {
        history.push({ sequence: point.sequence, pose, keyframe: point.isKeyframe });
      }
    }
    track.points = [...history, ...track.points].sort((a, b) => (a.sequence < b.sequence ? -1 : 1));
  } catch (error) {
    showError(describeError(error));
  }
  const maps = row?.session.pipeline?.mapping ?? false;
  $("viewer-panel").hidden = !maps;
  $("no-map").hidden = maps;
  drawSessionView(true);
  if (maps) {
    viewer.reset(id);
  }
}

let viewPending = false;
let keyframeChanged = false;
function scheduleSessionView(keyframe: boolean): void {
  keyframeChanged ||= keyframe;
  if (!viewPending) {
    viewPending = true;
    requestAnimationFrame(() => {
      viewPending = false;
      const changed = keyframeChanged;
      keyframeChanged = false;
      drawSessionView(changed);
    });
  }
}

function drawSessionView(keyframeChanged: boolean): void {
  if (!selected) {
    return;
  }
  const track = trackOf(selected);
  drawTopDown($("trajectory-top"), track);
  draw3d($("trajectory-3d"), track);
  if (keyframeChanged) {
    drawKeyframeColor(track.keyframeColor);
    void drawPixelMap("u-track", track.uTrack);
    void drawPixelMap("u-map", track.uMap);
    viewer.onKeyframe(track);
  }
}

let keyframeColorUrl: string | undefined;
function drawKeyframeColor(png: Uint8Array | undefined): void {
  $("keyframe-color-figure").classList.toggle("empty", !png);
  if (!png) {
    return;
  }
  if (keyframeColorUrl) {
    URL.revokeObjectURL(keyframeColorUrl);
  }
  keyframeColorUrl = URL.createObjectURL(new Blob([png as BlobPart], { type: "image/png" }));
  ($("keyframe-color") as HTMLImageElement).src = keyframeColorUrl;
}

async function pixelMapValues(map: PixelMap): Promise<Float32Array> {
  if (map.encoding === MapEncoding.F16) {
    return f16le(map.data);
  }
  const bitmap = await createImageBitmap(new Blob([map.data as BlobPart], { type: "image/png" }));
  const canvas = new OffscreenCanvas(bitmap.width, bitmap.height);
  const context = canvas.getContext("2d") as OffscreenCanvasRenderingContext2D;
  context.drawImage(bitmap, 0, 0);
  const rgba = context.getImageData(0, 0, bitmap.width, bitmap.height).data;
  const values = new Float32Array(bitmap.width * bitmap.height);
  for (let i = 0; i < values.length; i++) {
    values[i] = png8ToU(rgba[4 * i]);
  }
  return values;
}

function putValues(canvas: HTMLCanvasElement, width: number, height: number, rgba: Uint8ClampedArray): void {
  canvas.width = width;
  canvas.height = height;
  const context = canvas.getContext("2d") as CanvasRenderingContext2D;
  context.putImageData(new ImageData(rgba as Uint8ClampedArray<ArrayBuffer>, width, height), 0, 0);
}

function drawColorBar(canvas: HTMLCanvasElement): void {
  canvas.width = 128;
  canvas.height = 1;
  const values = Array.from({ length: 128 }, (_, i) => i / 127);
  putValues(canvas, 128, 1, heatmap(values, 0, 1));
}

async function drawPixelMap(id: string, map: PixelMap | undefined): Promise<void> {
  const figure = $(id + "-figure");
  figure.classList.toggle("empty", !map);
  if (!map) {
    return;
  }
  const values = await pixelMapValues(map);
  const [lo, hi] = finiteRange(values);
  putValues($(id), map.width, map.height, heatmap(values, lo, hi));
  drawColorBar($(id + "-bar"));
  $(id + "-range").textContent = `${lo.toFixed(2)} – ${hi.toFixed(2)}`;
}

/** Fits points (world x, z) into a canvas: top-down, x right, z up the screen. */
function drawTopDown(canvas: HTMLCanvasElement, track: SessionTrack): void {
  const context = prepare(canvas);
  const { width, height } = canvas;
  canvas.dataset.points = String(track.points.length);
  if (track.points.length === 0) {
    return;
  }
  const xs = track.points.map((p) => p.pose.t[0]);
  const zs = track.points.map((p) => p.pose.t[2]);
  const [x0, x1] = [Math.min(...xs), Math.max(...xs)];
  const [z0, z1] = [Math.min(...zs), Math.max(...zs)];
  const span = Math.max(x1 - x0, z1 - z0, 0.05);
  const scale = (Math.min(width, height) - 24) / span;
  const cx = (x0 + x1) / 2;
  const cz = (z0 + z1) / 2;
  const at = (p: Point): [number, number] => [width / 2 + (p.pose.t[0] - cx) * scale, height / 2 - (p.pose.t[2] - cz) * scale];
  context.strokeStyle = "#4ea1ff";
  context.lineWidth = 2;
  context.beginPath();
  track.points.forEach((p, i) => (i === 0 ? context.moveTo(...at(p)) : context.lineTo(...at(p))));
  context.stroke();
  context.fillStyle = "#ffb347";
  for (const p of track.points.filter((p) => p.keyframe)) {
    const [x, y] = at(p);
    context.fillRect(x - 2, y - 2, 4, 4);
  }
  label(context, `top-down (x–z), ${span.toFixed(2)} m across`);
}

/** The trajectory in 3-D from a fixed oblique view, each keyframe drawn as a small frustum. */
function draw3d(canvas: HTMLCanvasElement, track: SessionTrack): void {
  const context = prepare(canvas);
  const { width, height } = canvas;
  if (track.points.length === 0) {
    return;
  }
  const centre: Vec3 = [0, 0, 0];
  for (const p of track.points) {
    for (let k = 0; k < 3; k++) centre[k] += p.pose.t[k] / track.points.length;
  }
  let radius = 0.1;
  for (const p of track.points) {
    radius = Math.max(radius, Math.hypot(p.pose.t[0] - centre[0], p.pose.t[1] - centre[1], p.pose.t[2] - centre[2]));
  }
  // A view from above and behind the first camera: yaw 35°, pitch 30° (y is down in the API).
  const view = quatToMat([0, 0, 0, 1]);
  const yaw = (35 * Math.PI) / 180;
  const pitch = (30 * Math.PI) / 180;
  const project = (p: Vec3): [number, number] => {
    const d: Vec3 = [p[0] - centre[0], p[1] - centre[1], p[2] - centre[2]];
    const r = mulVec(view, d);
    const x = Math.cos(yaw) * r[0] - Math.sin(yaw) * r[2];
    const z = Math.sin(yaw) * r[0] + Math.cos(yaw) * r[2];
    const y = Math.cos(pitch) * r[1] - Math.sin(pitch) * z;
    const scale = (Math.min(width, height) * 0.42) / radius;
    return [width / 2 + x * scale, height / 2 + y * scale];
  };
  context.strokeStyle = "#4ea1ff";
  context.lineWidth = 1.5;
  context.beginPath();
  track.points.forEach((p, i) => (i === 0 ? context.moveTo(...project(p.pose.t)) : context.lineTo(...project(p.pose.t))));
  context.stroke();
  const size = radius * 0.06;
  context.strokeStyle = "#ffb347";
  for (const pose of track.keyframes.values()) {
    const r = quatToMat(pose.q);
    const corner = (u: number, v: number): Vec3 => {
      const c = mulVec(r, [u * size, v * size * 0.75, size]);
      return [pose.t[0] + c[0], pose.t[1] + c[1], pose.t[2] + c[2]];
    };
    const corners = [corner(-1, -1), corner(1, -1), corner(1, 1), corner(-1, 1)];
    const origin = project(pose.t);
    context.beginPath();
    for (const c of corners) {
      context.moveTo(...origin);
      context.lineTo(...project(c));
    }
    corners.forEach((c, i) => (i === 0 ? context.moveTo(...project(c)) : context.lineTo(...project(c))));
    context.closePath();
    context.stroke();
  }
  label(context, `3-D, ${track.keyframes.size} keyframes`);
}

function prepare(canvas: HTMLCanvasElement): CanvasRenderingContext2D {
  const rect = canvas.getBoundingClientRect();
  canvas.width = Math.max(120, Math.round(rect.width));
  canvas.height = Math.max(120, Math.round(rect.height));
  const context = canvas.getContext("2d") as CanvasRenderingContext2D;
  context.fillStyle = "#10151c";
  context.fillRect(0, 0, canvas.width, canvas.height);
  return context;
}

function label(context: CanvasRenderingContext2D, text: string): void {
  context.fillStyle = "#9aa7b4";
  context.font = "12px system-ui, sans-serif";
  context.fillText(text, 8, 16);
}

// ---------------------------------------------------------------------------------------------
// Render viewer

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

class Viewer {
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

  constructor(private readonly canvas: HTMLCanvasElement) {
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
    return client.render(request, { signal });
  }

  private show(response: RenderResponse, params: RenderParams): void {
    const { width, height } = response;
    let rgba: Uint8ClampedArray;
    let note = "";
    if (params.mode === "rgb") {
      rgba = rgbToRgba(response.rgb, width * height);
    } else {
      const values = f32le(params.mode === "depth" ? response.depth : response.uMap);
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
      for await (const chunk of client.exportMap({ sessionId: this.session })) {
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

const viewer = new Viewer($("viewer"));

// ---------------------------------------------------------------------------------------------
// Start

function start(): void {
  const input = $("token") as HTMLInputElement;
  input.value = token;
  $("token-form").addEventListener("submit", (e) => {
    e.preventDefault();
    token = input.value.trim();
    saveToken(token);
    showError(undefined);
  });
  drawColorBar($("u-track-bar"));
  drawColorBar($("u-map-bar"));
  setInterval(scheduleSessionsTable, 1000);
  void watch();
}

start();
