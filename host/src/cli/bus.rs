//! `navi bus-budget`: the I2C full-state cycle from the protocol's timing model.

use super::Context;

/// Arguments of `navi bus-budget`.
#[derive(Debug, clap::Args)]
pub struct BusBudgetArgs {
    /// Number of joints on the chain.
    #[arg(long, default_value_t = 6)]
    pub joints: u8,
    /// I2C clock (400000 Fast-mode, 1000000 Fast-mode Plus).
    #[arg(long, default_value_t = 400_000)]
    pub clock_hz: u32,
}

pub fn run(_args: &BusBudgetArgs, _ctx: &Context) -> anyhow::Result<()> {
    anyhow::bail!("not wired to the timing model yet")
}
