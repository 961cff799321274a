// Debouncing with the latest request winning, under fake timers.
import { test } from "node:test";
import assert from "node:assert/strict";
import { LatestOnly, type Timers } from "../src/latest";

class FakeTimers implements Timers {
  now = 0;
  private next = 1;
  private pending = new Map<number, { at: number; callback: () => void }>();
  set(callback: () => void, ms: number): unknown {
    const id = this.next++;
    this.pending.set(id, { at: this.now + ms, callback });
    return id;
  }
  clear(handle: unknown): void {
    this.pending.delete(handle as number);
  }
  advance(ms: number): void {
    this.now += ms;
    for (const [id, timer] of [...this.pending].sort((a, b) => a[1].at - b[1].at)) {
      if (timer.at <= this.now) {
        this.pending.delete(id);
        timer.callback();
      }
    }
  }
}

const tick = () => new Promise((resolve) => setImmediate(resolve));

test("a burst of requests issues only the last, after the pause", async () => {
  const timers = new FakeTimers();
  const issued: number[] = [];
  const shown: number[] = [];
  const latest = new LatestOnly<number, number>(
    async (p) => (issued.push(p), p * 10),
    (r) => shown.push(r),
    () => assert.fail("no error expected"),
    100,
    timers,
  );
  for (let i = 1; i <= 5; i++) {
    latest.request(i);
    timers.advance(50);
  }
  assert.deepEqual(issued, []);
  timers.advance(60);
  await tick();
  assert.deepEqual(issued, [5]);
  assert.deepEqual(shown, [50]);
});

test("an answer that arrives after a newer request is dropped, and the newer is shown", async () => {
  const timers = new FakeTimers();
  const resolvers: ((v: number) => void)[] = [];
  const aborted: boolean[] = [];
  const shown: number[] = [];
  const latest = new LatestOnly<number, number>(
    (_p, signal) =>
      new Promise((resolve) => {
        const k = resolvers.length;
        aborted.push(false);
        signal.addEventListener("abort", () => (aborted[k] = true));
        resolvers.push(resolve);
      }),
    (r) => shown.push(r),
    () => {},
    100,
    timers,
  );
  latest.issue(1);
  latest.issue(2);
  assert.deepEqual(aborted, [true, false], "the older request is aborted");
  resolvers[1](20);
  await tick();
  resolvers[0](10);
  await tick();
  assert.deepEqual(shown, [20]);
  assert.equal(latest.dropped, 1);
});

test("an error of the latest request is reported, one of a stale request is not", async () => {
  const timers = new FakeTimers();
  const errors: unknown[] = [];
  let call = 0;
  const latest = new LatestOnly<number, number>(
    () => (++call === 1 ? new Promise((_, reject) => setImmediate(() => reject(new Error("stale")))) : Promise.reject(new Error("latest"))),
    () => {},
    (e) => errors.push((e as Error).message),
    10,
    timers,
  );
  latest.issue(1);
  latest.issue(2);
  await tick();
  await tick();
  assert.deepEqual(errors, ["latest"]);
});
