//! Data-parallel training on the CPU's cores: a loss split into shards (each a sum over its
//! rows, scaled by its share), each shard's forward and backward pass on one core, and the
//! shards' gradients summed in shard order, so the result does not depend on the thread count.

use candle_core::backprop::GradStore;
use candle_core::{Result, Var};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

/// A unit of work for [`run_tasks`].
pub type Task<'a, T> = Box<dyn FnOnce() -> Result<T> + Send + 'a>;

/// Runs `tasks` on up to `threads` threads (the caller's among them), each task on one thread,
/// taken in list order as threads become free; their results in list order.
pub fn run_tasks<T: Send>(threads: usize, tasks: Vec<Task<'_, T>>) -> Result<Vec<T>> {
    let count = tasks.len();
    let slots: Vec<Mutex<Option<Task<'_, T>>>> =
        tasks.into_iter().map(|t| Mutex::new(Some(t))).collect();
    let results: Vec<Mutex<Option<Result<T>>>> = (0..count).map(|_| Mutex::new(None)).collect();
    let next = AtomicUsize::new(0);
    let work = || loop {
        let i = next.fetch_add(1, Ordering::Relaxed);
        if i >= count {
            break;
        }
        let task = slots[i]
            .lock()
            .expect("not poisoned")
            .take()
            .expect("taken once");
        *results[i].lock().expect("not poisoned") = Some(task());
    };
    std::thread::scope(|scope| {
        let helpers: Vec<_> = (1..threads.min(count)).map(|_| scope.spawn(work)).collect();
        work();
        for h in helpers {
            h.join().unwrap_or_else(|p| std::panic::resume_unwind(p));
        }
    });
    results
        .into_iter()
        .map(|r| {
            r.into_inner()
                .expect("not poisoned")
                .expect("every task ran")
        })
        .collect()
}

/// The gradients of `vars` summed over the shards' stores, in shard order (a variable no
/// shard reached has none).
pub fn summed_grads<'a>(
    vars: &[Var],
    shards: impl IntoIterator<Item = &'a GradStore> + Clone,
) -> Result<GradStore> {
    let mut total = GradStore::default();
    for v in vars {
        let mut sum: Option<candle_core::Tensor> = None;
        for part in shards.clone() {
            if let Some(g) = part.get(v) {
                sum = Some(match sum {
                    Some(s) => (s + g)?,
                    None => g.clone(),
                });
            }
        }
        if let Some(sum) = sum {
            total.insert(v, sum);
        }
    }
    Ok(total)
}

/// The half-open ranges of `count` items in `shards` consecutive parts, as equal as possible
/// (part `i` starts at `i * count / shards`).
pub fn shard_ranges(count: usize, shards: usize) -> Vec<std::ops::Range<usize>> {
    (0..shards)
        .map(|i| i * count / shards..(i + 1) * count / shards)
        .collect()
}
