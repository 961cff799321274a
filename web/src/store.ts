// What the page knows of each session: its description and live counters, and its
// trajectory, keyframe poses and newest keyframe images, kept from WatchSession's events.

import { SessionState, PipelineProfile, TrackingState, type PixelMap, type Pose as ProtoPose, type Session, type TrackUpdate } from "./gen/scout/v1/scout_pb";
import type { Pose } from "./camera";
import { StageMeans } from "./stages";

export interface SessionRow {
  session: Session;
  /** Frame arrival times (ms) of the last few seconds, for frames/s. */
  arrivals: number[];
  latencyMs?: number;
  computeMs?: number;
  /** The BA tracker's time per frame by stage, over the last frames. */
  stages: StageMeans;
}

export interface Point {
  sequence: bigint;
  pose: Pose;
  keyframe: boolean;
}

export interface SessionTrack {
  points: Point[];
  /** Keyframe poses by keyframe index. */
  keyframes: Map<number, Pose>;
  lastKeyframe?: number;
  uTrack?: PixelMap;
  uMap?: PixelMap;
  /** The newest keyframe's input colour (PNG), as the watch stream sends it. */
  keyframeColor?: Uint8Array;
}

export const rows = new Map<string, SessionRow>();
const tracks = new Map<string, SessionTrack>();

export function poseOf(pose: ProtoPose | undefined): Pose | undefined {
  if (!pose?.translation || !pose.rotation) {
    return undefined;
  }
  const { translation: t, rotation: q } = pose;
  return { t: [t.x, t.y, t.z], q: [q.x, q.y, q.z, q.w] };
}

export function trackOf(id: string): SessionTrack {
  let track = tracks.get(id);
  if (!track) {
    track = { points: [], keyframes: new Map() };
    tracks.set(id, track);
  }
  return track;
}

const PROFILE_NAMES: Partial<Record<PipelineProfile, string>> = {
  [PipelineProfile.SCOUT]: "scout",
  [PipelineProfile.FAST]: "fast",
};
const TRACKING_NAMES: Partial<Record<TrackingState, string>> = {
  [TrackingState.OK]: "ok",
  [TrackingState.LOST]: "lost",
  [TrackingState.RELOCALIZED]: "relocalised",
};
const STATE_NAMES: Partial<Record<SessionState, string>> = {
  [SessionState.ACTIVE]: "active",
  [SessionState.CLOSING]: "closing",
  [SessionState.CLOSED]: "closed",
  [SessionState.FAILED]: "failed",
};

export const profileName = (session: Session): string =>
  PROFILE_NAMES[session.pipeline?.profile ?? PipelineProfile.UNSPECIFIED] ?? "?";
export const trackingName = (state: TrackingState): string => TRACKING_NAMES[state] ?? "–";
export const stateName = (state: SessionState): string => STATE_NAMES[state] ?? "?";

export function fps(row: SessionRow): number {
  const now = performance.now();
  row.arrivals = row.arrivals.filter((t) => now - t < 5000);
  if (row.arrivals.length < 2) {
    return 0;
  }
  return ((row.arrivals.length - 1) * 1000) / (row.arrivals[row.arrivals.length - 1] - row.arrivals[0]);
}

export function upsertSession(session: Session): void {
  const row = rows.get(session.id);
  if (row) {
    row.session = session;
  } else {
    rows.set(session.id, { session, arrivals: [], stages: new StageMeans() });
  }
}

/** Records a tracked frame of session `id`. */
export function recordFrame(id: string, update: TrackUpdate, keyframeColor: Uint8Array): void {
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
    row.stages.push(update.stats?.stages);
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
}
