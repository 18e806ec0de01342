//! The one place where the seed paper's units (milliseconds, centimetres) become SI.
//! The paper's shuttlecock constants: c_y2 = -0.00187 per ms (seed Sec. 3.3), c_z3 = -1.2 cm/ms (Sec. 3.4).

/// Seed c_y2 for the shuttlecock, converted: -0.00187 /ms = -1.87 /s.
pub const SEED_SHUTTLECOCK_C_Y2_PER_S: f64 = -0.00187 * 1000.0;
/// Seed c_z3 for the shuttlecock, converted: -1.2 cm/ms = -1.2e-2 m / 1e-3 s = -12 m/s.
pub const SEED_SHUTTLECOCK_C_Z3_M_PER_S: f64 = -1.2 * 1e-2 / 1e-3;
/// Standard gravity, m/s^2 (the seed uses g = 9.8).
pub const G: f64 = 9.80665;
