//! Why this store does not use `sequential-storage` (the issue's
//! suggestion): the same power-cut model as `power_cut.rs`, applied to its
//! map. It survives clean cuts and torn word writes, but a page erase cut
//! so that the page's *end* is erased and its *start* is not (the order
//! inside a sector erase is unspecified; embedded-storage calls the page
//! "undefined") makes the next fetch return a value several saves old.
//! If an upgrade makes this test fail, the crate may have become usable.

use core::future::Future;
use core::pin::pin;
use core::task::{Context, Poll, Waker};

use embedded_storage::nor_flash::{ErrorType, NorFlash, ReadNorFlash};
use navi_store::ram::{Cut, RamFlash};
use sequential_storage::cache::Cache;
use sequential_storage::map::{MapConfig, MapStorage};

type Small = RamFlash<1024, 256>;

/// Blocking flash behind the async traits (every future is ready at once).
struct Async<'a>(&'a mut Small);

impl ErrorType for Async<'_> {
    type Error = <Small as ErrorType>::Error;
}

impl embedded_storage_async::nor_flash::ReadNorFlash for Async<'_> {
    const READ_SIZE: usize = Small::READ_SIZE;
    async fn read(&mut self, offset: u32, bytes: &mut [u8]) -> Result<(), Self::Error> {
        self.0.read(offset, bytes)
    }
    fn capacity(&self) -> usize {
        self.0.capacity()
    }
}

impl embedded_storage_async::nor_flash::NorFlash for Async<'_> {
    const WRITE_SIZE: usize = Small::WRITE_SIZE;
    const ERASE_SIZE: usize = Small::ERASE_SIZE;
    async fn erase(&mut self, from: u32, to: u32) -> Result<(), Self::Error> {
        self.0.erase(from, to)
    }
    async fn write(&mut self, offset: u32, bytes: &[u8]) -> Result<(), Self::Error> {
        self.0.write(offset, bytes)
    }
}

fn ready<T>(fut: impl Future<Output = T>) -> T {
    let mut fut = pin!(fut);
    match fut.as_mut().poll(&mut Context::from_waker(Waker::noop())) {
        Poll::Ready(v) => v,
        Poll::Pending => panic!("blocking flash never pends"),
    }
}

/// A 60-byte value tagged `k` (the size of a joint record: 3 per page).
fn value(k: u8) -> [u8; 60] {
    [k; 60]
}

fn store(f: &mut Small, k: u8) -> bool {
    let mut map =
        MapStorage::<u8, _, _>::new(Async(f), MapConfig::new(0..1024), Cache::new_uncached());
    let mut buf = [0u8; 128];
    ready(map.store_item(&mut buf, &1u8, &&value(k)[..])).is_ok()
}

fn fetch(f: &mut Small) -> Option<u8> {
    let mut map =
        MapStorage::<u8, _, _>::new(Async(f), MapConfig::new(0..1024), Cache::new_uncached());
    let mut buf = [0u8; 128];
    match ready(map.fetch_item::<&[u8]>(&mut buf, &1u8)) {
        Ok(Some(v)) => Some(v[0]),
        _ => None,
    }
}

/// Every cut point and mode of the save of value 9 over values 0..=8;
/// returns the values loaded after each cut, by mode.
fn loads_after_cuts() -> Vec<(Cut, Option<u8>)> {
    let mut flash = Small::new();
    for k in 0..9 {
        assert!(store(&mut flash, k));
    }
    let mut dry = flash.clone();
    dry.reset_ops();
    assert!(store(&mut dry, 9));
    let mut seen = Vec::new();
    for n in 0..dry.ops() {
        for how in [Cut::Clean, Cut::Torn, Cut::TornTail] {
            let mut f = flash.clone();
            f.cut_after(n, how);
            assert!(!store(&mut f, 9));
            f.power_on();
            seen.push((how, fetch(&mut f)));
        }
    }
    seen
}

#[test]
fn sequential_storage_8_survives_clean_cuts_and_head_first_torn_erases() {
    for (how, got) in loads_after_cuts() {
        if how != Cut::TornTail {
            assert!(matches!(got, Some(8 | 9)), "{how:?}: loaded {got:?}");
        }
    }
}

#[test]
fn sequential_storage_8_loads_a_stale_value_after_a_tail_first_torn_erase() {
    let stale: Vec<_> = loads_after_cuts()
        .into_iter()
        .filter(|(how, got)| *how == Cut::TornTail && !matches!(got, Some(8 | 9)))
        .collect();
    assert!(
        stale.iter().any(|(_, got)| *got == Some(0)),
        "expected the stale value 0 after a tail-first torn erase, got {stale:?}"
    );
}
