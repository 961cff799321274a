// Where a session's tracking time goes: the BA tracker's stage times (TrackStats.stages) averaged
// over its last frames, as the session view shows them. Keyframe work comes in bursts (a frame
// that becomes a keyframe pays local BA and the uncertainty training), so a single frame says
// little; the mean over a window is the frame rate's breakdown.

/** One frame's stage times, milliseconds (the fields of scout.v1.StageTimes). */
export interface Stages {
  prepareMs: number;
  uncertaintyMs: number;
  motionMs: number;
  refinementMs: number;
  keyframeMs: number;
}

/** The stages in the order the tracker runs them, with the names the page shows. */
const NAMES: [keyof Stages, string][] = [
  ["prepareMs", "prepare"],
  ["uncertaintyMs", "own uncertainty"],
  ["motionMs", "motion-only BA"],
  ["refinementMs", "refinement"],
  ["keyframeMs", "keyframe work"],
];

/** The mean stage times of the newest `capacity` frames that had them. */
export class StageMeans {
  private frames: Stages[] = [];

  constructor(private readonly capacity = 30) {}

  /** Records a frame's stage times; frames without them (the fast profile) are skipped. */
  push(stages: Stages | undefined): void {
    if (!stages) {
      return;
    }
    this.frames.push(stages);
    if (this.frames.length > this.capacity) {
      this.frames.shift();
    }
  }

  /** Frames the means are over. */
  get count(): number {
    return this.frames.length;
  }

  /** The mean of each stage, in tracker order, with the total; `undefined` before any frame. */
  means(): { name: string; ms: number }[] | undefined {
    if (this.frames.length === 0) {
      return undefined;
    }
    const n = this.frames.length;
    return NAMES.map(([key, name]) => ({ name, ms: this.frames.reduce((sum, f) => sum + f[key], 0) / n }));
  }

  /** One line for the session view, e.g. "tracking per frame (last 30): prepare 11.5 · … ms". */
  summary(): string | undefined {
    const means = this.means();
    if (!means) {
      return undefined;
    }
    const total = means.reduce((sum, m) => sum + m.ms, 0);
    const parts = means.map((m) => `${m.name} ${m.ms.toFixed(1)}`).join(" · ");
    return `tracking per frame (mean of the last ${this.count}): ${parts} ms; total ${total.toFixed(1)} ms`;
  }
}
