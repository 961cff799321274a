//! Deterministic data parallelism for the engine's independent per-item work (one keyframe's
//! uncertainty gradient, one edge's MFC): scoped threads take the items one at a time from a
//! shared queue, and the results come back in item order.
//!
//! Callers fold the results sequentially in that order, so a parallel run gives bit-identical
//! numbers to a single-threaded one: no reduction happens across threads. A session's work is
//! a few milliseconds per call, so threads are scoped per call (tens of microseconds to start)
//! rather than kept in a pool that every session would have to share.

/// The most threads one call uses: a tracking session's calls are small, and a server runs
/// several sessions at once.
const MAX_THREADS: usize = 4;

/// The cores this process may use, asked once: `available_parallelism` reads the cgroup's CPU
/// quota from files on every call, and the mapper asks on every iteration.
fn available_cores() -> usize {
    static CORES: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *CORES.get_or_init(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

/// How many threads [`map_ordered`] uses for `items` items.
pub fn threads_for(items: usize) -> usize {
    available_cores().min(MAX_THREADS).min(items).max(1)
}

/// `items.iter().map(f).collect()`, on up to [`threads_for`] threads (the calling thread among
/// them), each taking the next item as it finishes one, so items of uneven cost (keyframes with
/// more edges) balance. A panic in `f` is re-raised on the caller.
pub fn map_ordered<T, R, F>(items: &[T], f: F) -> Vec<R>
where
    T: Sync,
    R: Send,
    F: Fn(&T) -> R + Sync,
{
    if threads_for(items.len()) <= 1 {
        return items.iter().map(&f).collect();
    }
    in_item_order(items.iter(), items.len(), &f)
}

/// [`map_ordered`] over mutable items: each item is borrowed mutably by the one thread that
/// takes it.
pub fn map_ordered_mut<T, R, F>(items: &mut [T], f: F) -> Vec<R>
where
    T: Send,
    R: Send,
    F: Fn(&mut T) -> R + Sync,
{
    let total = items.len();
    if threads_for(total) <= 1 {
        return items.iter_mut().map(&f).collect();
    }
    in_item_order(items.iter_mut(), total, &f)
}

/// Maps the `total` items of `items` with `f` through [`for_each_dynamic`], each result into its
/// item's slot, so they come back in item order and every item's result is computed by one
/// thread alone: the numbers are those of a sequential map.
fn in_item_order<I, R, F>(items: I, total: usize, f: &F) -> Vec<R>
where
    I: Iterator + Send,
    I::Item: Send,
    R: Send,
    F: Fn(I::Item) -> R + Sync,
{
    let mut slots: Vec<Option<R>> = std::iter::repeat_with(|| None).take(total).collect();
    for_each_dynamic(items.zip(slots.iter_mut()), threads_for(total), |(item, slot)| *slot = Some(f(item)));
    slots.into_iter().flatten().collect()
}

/// Calls `f` on every item of `items` on up to `threads` threads (the calling thread among
/// them), each thread taking the next item as it finishes one, so items of uneven cost (a
/// rasteriser's tiles) balance. Each item is handed to one thread only; `f` writes its result
/// through the item (a mutable slice of its own), so the outcome does not depend on the number
/// of threads. A panic in `f` is re-raised on the caller.
pub fn for_each_dynamic<I, F>(items: I, threads: usize, f: F)
where
    I: Iterator + Send,
    I::Item: Send,
    F: Fn(I::Item) + Sync,
{
    if threads <= 1 {
        items.for_each(f);
        return;
    }
    let queue = std::sync::Mutex::new(items);
    // The lock is held only to take the next item; a poisoned queue means another thread
    // panicked, which the scope re-raises, so the remaining items are left.
    let next = || queue.lock().ok().and_then(|mut q| q.next());
    let work = || {
        while let Some(item) = next() {
            f(item);
        }
    };
    std::thread::scope(|scope| {
        let helpers: Vec<_> = (1..threads).map(|_| scope.spawn(work)).collect();
        work();
        for helper in helpers {
            if let Err(panic) = helper.join() {
                std::panic::resume_unwind(panic);
            }
        }
    });
}

/// Runs `side`, where there is one, on a scoped thread while `main` runs on the calling
/// thread, and returns both results; serially (`side` first) where the process has one core,
/// and with no thread at all when `side` is `None`. For independent work of a few milliseconds
/// beside a parallel pass that balances its own items (a rasteriser's tile queue absorbs the
/// core `side` takes). A panic in `side` is re-raised on the caller.
pub fn beside<A, B>(side: Option<impl FnOnce() -> A + Send>, main: impl FnOnce() -> B) -> (Option<A>, B)
where
    A: Send,
{
    let Some(side) = side else { return (None, main()) };
    if available_cores() <= 1 {
        let a = side();
        return (Some(a), main());
    }
    std::thread::scope(|scope| {
        let helper = scope.spawn(side);
        let b = main();
        match helper.join() {
            Ok(a) => (Some(a), b),
            Err(panic) => std::panic::resume_unwind(panic),
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn beside_returns_both_results_runs_no_side_when_none_and_re_raises_a_panic_of_the_side() {
        let data: Vec<u64> = (1..=100).collect();
        let (side, main) = beside(Some(|| data.iter().sum::<u64>()), || data.iter().map(|v| v * v).sum::<u64>());
        assert_eq!((side, main), (Some(5050), 338_350));
        let (none, main) = beside(None::<fn() -> u64>, || 7);
        assert_eq!((none, main), (None, 7));
        let caught = std::panic::catch_unwind(|| beside(Some(|| panic!("side failed")), || 1));
        assert!(caught.is_err());
    }

    #[test]
    fn results_come_back_in_item_order_for_every_length() {
        for n in [0usize, 1, 2, 3, 7, 64] {
            let items: Vec<usize> = (0..n).collect();
            let squares = map_ordered(&items, |&i| i * i);
            assert_eq!(squares, items.iter().map(|&i| i * i).collect::<Vec<_>>(), "n = {n}");
        }
    }

    #[test]
    fn mutable_items_are_each_visited_once() {
        let mut items: Vec<usize> = (0..9).collect();
        let old = map_ordered_mut(&mut items, |i| {
            let old = *i;
            *i *= 10;
            old
        });
        assert_eq!(old, (0..9).collect::<Vec<_>>());
        assert_eq!(items, (0..9).map(|i| i * 10).collect::<Vec<_>>());
    }

    #[test]
    fn a_panic_in_a_helper_reaches_the_caller() {
        let items: Vec<usize> = (0..16).collect();
        let result = std::panic::catch_unwind(|| map_ordered(&items, |&i| if i == 15 { panic!("item 15") } else { i }));
        assert!(result.is_err());
    }

    #[test]
    fn dynamic_items_are_each_visited_once_for_every_thread_count() {
        for threads in [1usize, 2, 3, 8] {
            let mut items: Vec<usize> = (0..37).collect();
            for_each_dynamic(items.iter_mut(), threads, |i| *i = *i * 3 + 1);
            assert_eq!(items, (0..37).map(|i| i * 3 + 1).collect::<Vec<_>>(), "threads = {threads}");
        }
    }

    #[test]
    fn a_panic_in_a_dynamic_item_reaches_the_caller() {
        let mut items: Vec<usize> = (0..16).collect();
        let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            for_each_dynamic(items.iter_mut(), 2, |i| assert!(*i != 11, "item 11"));
        }));
        assert!(result.is_err());
    }
}
