// Scout's page: live sessions (WatchSession), a session view (the newest keyframe's colour and
// uncertainty maps, the trajectory top-down and in 3-D with keyframe frusta) and a render viewer
// for sessions that map. This module wires them: the watch loop, the table, selection, redraws.

import { savedToken, saveToken, scoutClient } from "./api";
import { drawKeyframeColor, drawPixelMap } from "./maps";
import { draw3d, drawTopDown } from "./plots";
import { fps, poseOf, profileName, recordFrame, rows, stateName, trackOf, trackingName, upsertSession, type Point } from "./store";
import type { TrackUpdate } from "./gen/scout/v1/scout_pb";
import { $, describeError, drawColorBar, setStatus, showError } from "./ui";
import { Viewer } from "./viewer";

let token = savedToken();
const client = scoutClient(window.location.origin, () => token);
let selected: string | undefined;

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
      ["state", s.failure ? `${stateName(s.state)}: ${s.failure}` : stateName(s.state)],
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

function onFrame(id: string, update: TrackUpdate, keyframeColor: Uint8Array): void {
  recordFrame(id, update, keyframeColor);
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
          case "failed":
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

async function select(id: string): Promise<void> {
  selected = id;
  renderSessions();
  const row = rows.get(id);
  $("session-panel").hidden = false;
  $("session-title").textContent = row?.session.name || id;
  $("session-pipeline").textContent = row?.session.pipelineDescription ?? "";
  showStages(id);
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

/** The selected session's time per frame by stage (the fast profile has none: the line hides). */
function showStages(id: string): void {
  const line = $("session-stages");
  const summary = rows.get(id)?.stages.summary();
  line.hidden = summary === undefined;
  line.textContent = summary ?? "";
}

function drawSessionView(keyframeChanged: boolean): void {
  if (!selected) {
    return;
  }
  showStages(selected);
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

const viewer = new Viewer($("viewer"), client);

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
