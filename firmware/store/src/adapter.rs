//! Drives `sequential-storage` (async) over a blocking
//! `embedded-storage` NOR flash: [`Blocking`] turns a blocking flash into an
//! async one whose futures are ready at once, and [`block_on`] polls a
//! future to completion without an executor.
//!
//! Why not `embassy-futures::block_on`: the host tests, the emulator and the
//! board all use blocking flash drivers (embassy-stm32's `Blocking` flash
//! regions, [`crate::ram::RamFlash`]), so every future here completes on its
//! first poll; a 20-line poll loop is all that is needed and keeps the crate
//! free of an executor dependency.

use core::future::Future;
use core::pin::pin;
use core::task::{Context, Poll, Waker};

use embedded_storage::nor_flash::{ErrorType, NorFlash, ReadNorFlash};

/// A blocking NOR flash seen through the async `embedded-storage-async`
/// traits. Each operation runs to completion inside the first poll.
pub(crate) struct Blocking<F>(pub F);

impl<F: ErrorType> ErrorType for Blocking<F> {
    type Error = F::Error;
}

impl<F: ReadNorFlash> embedded_storage_async::nor_flash::ReadNorFlash for Blocking<F> {
    const READ_SIZE: usize = F::READ_SIZE;

    async fn read(&mut self, offset: u32, bytes: &mut [u8]) -> Result<(), Self::Error> {
        self.0.read(offset, bytes)
    }

    fn capacity(&self) -> usize {
        self.0.capacity()
    }
}

impl<F: NorFlash> embedded_storage_async::nor_flash::NorFlash for Blocking<F> {
    const WRITE_SIZE: usize = F::WRITE_SIZE;
    const ERASE_SIZE: usize = F::ERASE_SIZE;

    async fn erase(&mut self, from: u32, to: u32) -> Result<(), Self::Error> {
        self.0.erase(from, to)
    }

    async fn write(&mut self, offset: u32, bytes: &[u8]) -> Result<(), Self::Error> {
        self.0.write(offset, bytes)
    }
}

/// Polls `fut` until it completes, at most `MAX_POLLS` times.
///
/// Over [`Blocking`] flash nothing in `sequential-storage` ever returns
/// `Pending` (it awaits only flash operations), so the first poll
/// completes. The bound keeps the wait finite should a future flash driver
/// pend anyway: the caller then gets `None` (reported as
/// [`crate::StoreError::WouldBlock`]) instead of a hang.
pub(crate) fn block_on<T>(fut: impl Future<Output = T>) -> Option<T> {
    const MAX_POLLS: usize = 16;
    let mut fut = pin!(fut);
    let mut cx = Context::from_waker(Waker::noop());
    for _ in 0..MAX_POLLS {
        if let Poll::Ready(v) = fut.as_mut().poll(&mut cx) {
            return Some(v);
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A future that pends `n` times before completing.
    struct PendN(usize);
    impl Future for PendN {
        type Output = u8;
        fn poll(mut self: core::pin::Pin<&mut Self>, _cx: &mut Context<'_>) -> Poll<u8> {
            if self.0 == 0 {
                Poll::Ready(7)
            } else {
                self.0 -= 1;
                Poll::Pending
            }
        }
    }

    #[test]
    fn block_on_completes_ready_and_briefly_pending_futures() {
        assert_eq!(block_on(async { 3 }), Some(3));
        assert_eq!(block_on(PendN(5)), Some(7));
    }

    #[test]
    fn block_on_gives_up_on_a_future_that_never_completes() {
        assert_eq!(block_on(PendN(1_000)), None);
    }
}
