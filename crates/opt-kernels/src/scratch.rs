//! Per-thread scratch buffers for kernels that overwrite every element they use (im2col tiles,
//! products written without accumulation): a buffer is allocated and zero-filled once per thread
//! and size, not once per call.

use std::cell::RefCell;
use std::ops::{Deref, DerefMut};

/// Buffers a thread keeps between calls; more in use at once are allocated and dropped.
const KEPT_PER_THREAD: usize = 4;

thread_local! {
    static FREE: RefCell<Vec<Vec<f32>>> = const { RefCell::new(Vec::new()) };
}

/// `len` float32 values of unspecified content (earlier calls' values): the caller writes every
/// element before reading it. Returned to the thread's free list when dropped.
pub(crate) fn take(len: usize) -> Scratch {
    let mut buf = FREE
        .with(|free| free.borrow_mut().pop())
        .unwrap_or_default();
    if buf.len() < len {
        buf.resize(len, 0.0);
    }
    Scratch { buf, len }
}

/// A scratch buffer of [`take`].
pub(crate) struct Scratch {
    buf: Vec<f32>,
    len: usize,
}

impl Deref for Scratch {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        &self.buf[..self.len]
    }
}

impl DerefMut for Scratch {
    fn deref_mut(&mut self) -> &mut [f32] {
        &mut self.buf[..self.len]
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let buf = std::mem::take(&mut self.buf);
        // `try_with`: a thread being torn down drops the buffer instead.
        let _ = FREE.try_with(|free| {
            let mut free = free.borrow_mut();
            if free.len() < KEPT_PER_THREAD {
                free.push(buf);
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buffers_are_reused_and_sized_to_the_request() {
        let ptr = {
            let mut a = take(100);
            a.fill(7.0);
            a.as_ptr()
        };
        let b = take(50);
        assert_eq!(b.len(), 50);
        assert_eq!(b.as_ptr(), ptr, "the freed buffer is handed out again");
        let c = take(200);
        assert_eq!(c.len(), 200);
        assert_ne!(c.as_ptr(), b.as_ptr(), "two live buffers are distinct");
    }
}
