//! Work split over scoped threads of our own.
//!
//! Not rayon's pool: candle's ops run on that pool, and with `RAYON_NUM_THREADS=1` (how
//! `fiveshot` runs candle for data-parallel work: one op per core, docs/MODELS.md) it has a
//! single thread, so work put on it would run one item after the other.

/// `f` of every item, item `i` on thread `i % threads` (thread 0 is the calling thread), the
/// results in item order. One thread (or one item) runs everything here. A panic on a worker
/// thread is resumed on the caller.
pub fn map_on_threads<T: Sync, R: Send>(
    items: &[T],
    threads: usize,
    f: impl Fn(&T) -> R + Sync,
) -> Vec<R> {
    let threads = threads.clamp(1, items.len().max(1));
    if threads == 1 {
        return items.iter().map(f).collect();
    }
    let every = |first: usize| -> Vec<(usize, R)> {
        (first..items.len())
            .step_by(threads)
            .map(|i| (i, f(&items[i])))
            .collect()
    };
    let mut done = std::thread::scope(|scope| {
        let every = &every;
        let handles: Vec<_> = (1..threads)
            .map(|t| scope.spawn(move || every(t)))
            .collect();
        let mut done = every(0);
        for h in handles {
            match h.join() {
                Ok(part) => done.extend(part),
                Err(panic) => std::panic::resume_unwind(panic),
            }
        }
        done
    });
    done.sort_by_key(|(i, _)| *i);
    done.into_iter().map(|(_, r)| r).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn results_come_back_in_order_from_the_threads_asked_for() {
        let items: Vec<usize> = (0..7).collect();
        for threads in [0, 1, 2, 3, 7, 12] {
            let got = map_on_threads(&items, threads, |&i| (i * 10, std::thread::current().id()));
            let values: Vec<usize> = got.iter().map(|(v, _)| *v).collect();
            assert_eq!(values, (0..7).map(|i| i * 10).collect::<Vec<_>>());
            let mut ids: Vec<_> = got.iter().map(|(_, id)| *id).collect();
            ids.sort_by_key(|id| format!("{id:?}"));
            ids.dedup();
            assert_eq!(ids.len(), threads.clamp(1, 7), "{threads} threads");
            assert_eq!(got[0].1, std::thread::current().id(), "item 0 runs here");
        }
        assert!(map_on_threads(&[] as &[u8], 4, |_| ()).is_empty());
    }

    #[test]
    #[should_panic(expected = "item 3")]
    fn a_worker_panic_reaches_the_caller() {
        let items: Vec<usize> = (0..4).collect();
        map_on_threads(&items, 2, |&i| assert!(i != 3, "item 3"));
    }
}
