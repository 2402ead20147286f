//! Crate-private logging shim: state transitions go to defmt when the
//! `defmt` feature is on, nowhere otherwise. Declared first in lib.rs.

#[cfg(feature = "defmt")]
pub(crate) fn trace_transition<S: defmt::Format>(what: &str, from: &S, to: &S) {
    defmt::debug!("{=str}: {} => {}", what, from, to);
}

#[cfg(not(feature = "defmt"))]
pub(crate) fn trace_transition<S>(_what: &str, _from: &S, _to: &S) {}
