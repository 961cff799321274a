// Debounced requests where only the latest answer counts: the render viewer asks for a render on
// every camera change, but only after the changes pause, and an answer to an older request
// (overtaken by a newer one) is dropped. Pure logic, tested in test/latest.test.ts with fake
// timers.

export interface Timers {
  set(callback: () => void, ms: number): unknown;
  clear(handle: unknown): void;
}

export const browserTimers: Timers = {
  set: (callback, ms) => setTimeout(callback, ms),
  clear: (handle) => clearTimeout(handle as ReturnType<typeof setTimeout>),
};

export class LatestOnly<P, R> {
  private timer: unknown = undefined;
  private issued = 0;
  private controller: AbortController | undefined;
  /** Answers dropped because a newer request was issued meanwhile. */
  dropped = 0;

  constructor(
    private readonly run: (params: P, signal: AbortSignal) => Promise<R>,
    private readonly onResult: (result: R, params: P) => void,
    private readonly onError: (error: unknown, params: P) => void,
    private readonly delayMs: number,
    private readonly timers: Timers = browserTimers,
  ) {}

  /** Asks for `params`; a later call within `delayMs` replaces it. */
  request(params: P): void {
    if (this.timer !== undefined) {
      this.timers.clear(this.timer);
    }
    this.timer = this.timers.set(() => {
      this.timer = undefined;
      this.issue(params);
    }, this.delayMs);
  }

  /** Issues `params` now, superseding anything in flight. */
  issue(params: P): void {
    const id = ++this.issued;
    this.controller?.abort();
    const controller = new AbortController();
    this.controller = controller;
    this.run(params, controller.signal).then(
      (result) => {
        if (id === this.issued) {
          this.onResult(result, params);
        } else {
          this.dropped++;
        }
      },
      (error) => {
        if (id === this.issued) {
          this.onError(error, params);
        } else {
          this.dropped++;
        }
      },
    );
  }
}
