//! Realistic sensors for the simulated drives: encoder quantization, a
//! drive-style velocity estimate from the quantized encoder, current-sensor
//! noise of a stated level, and a measurement delay of whole periods.
//!
//! Noise is deterministic: a seeded xorshift64* generator, each sample the
//! sum of four uniform draws scaled to unit variance (an Irwin-Hall
//! approximation of a Gaussian, bounded at +/-3.46 sigma, no elementary
//! functions). White noise of rms `sigma` per sample at period `dt` has a
//! one-sided density `sigma * sqrt(2 dt)` (A/sqrt(Hz)); at 1 ms, 0.1 A rms
//! is 4.5 mA/sqrt(Hz).

use crate::clock::Nanos;
use serde::{Deserialize, Serialize};

/// The finest encoder a simulated drive may model, counts per turn of the
/// modelled shaft: 2^30. The finest shaft encoders a steering actuator
/// carries are 24-bit; 2^30 leaves a 64:1 gear behind one (the front
/// axle's counts are at the pinion), and the quantizer is exact far
/// beyond it.
pub const MAX_ENCODER_COUNTS: u32 = 1 << 30;

/// The coarsest steering-wheel encoder the engine's angle-jump check
/// (`[faults] max_wheel_rate_deg_s`, `engine::Reason::AngleJump`) can work
/// with at that rate and a period of `period_ms`, counts per turn.
///
/// The check faults when the reading moves by more than
/// `s = max_wheel_rate * period` in one tick. A reading quantized to a
/// count `q` is within `q/2` of the true angle, so over one tick it moves
/// by at most the true motion plus `q`. With `q <= s/2` a wheel turning at
/// up to half the plausible maximum rate never trips the check (`s/2 + q <=
/// s`), and one count is a step of half the threshold. So the count must
/// be at most `s/2`: at least `720 / s` counts per turn with `s` in
/// degrees, `720000 / (max_wheel_rate_deg_s * period_ms)`, rounded up
/// (360 at the default 2000 deg/s and 1 ms: one degree per count). A
/// coarser encoder makes every step of one count look like a jump, and a
/// run ends in `AngleJump` as soon as the wheel turns. (0, the exact
/// angle, is always allowed.)
pub fn min_wheel_encoder_counts(max_wheel_rate_deg_s: f64, period_ms: f64) -> u32 {
    let n = libm::ceil(720_000.0 / (max_wheel_rate_deg_s * period_ms));
    if n.is_finite() && n >= 1.0 {
        // at most MAX_ENCODER_COUNTS for any rate and period the
        // configuration allows; larger asks for more than any encoder
        n.min(f64::from(MAX_ENCODER_COUNTS)) as u32
    } else {
        1
    }
}

/// Checks the encoder counts of a simulated drive: 0 (the exact angle) or
/// a whole number up to [`MAX_ENCODER_COUNTS`], on the steering wheel
/// (`wheel` gives the angle-jump check's `(max_wheel_rate_deg_s,
/// period_ms)`) at least [`min_wheel_encoder_counts`]. The error names
/// `key` in `source`, the value and the allowed range.
pub fn check_encoder_counts(
    source: &str,
    key: &str,
    counts: u32,
    wheel: Option<(f64, f64)>,
) -> Result<(), crate::config::ConfigError> {
    let min = wheel.map_or(1, |(rate, period)| min_wheel_encoder_counts(rate, period));
    if counts == 0 || (min..=MAX_ENCODER_COUNTS).contains(&counts) {
        return Ok(());
    }
    let why = match wheel {
        Some((rate, period)) if counts < min => format!(
            " (one count may be at most half the angle-jump threshold, \
             faults.max_wheel_rate_deg_s = {rate} deg/s over period_ms = {period} ms: \
             {} deg per tick; docs/daemon.md)",
            rate * period * 1e-3
        ),
        _ => String::new(),
    };
    Err(crate::config::ConfigError {
        source_name: source.to_string(),
        key: key.to_string(),
        message: format!(
            "value {counts} is out of range: expected 0 (the exact angle) or a count per turn \
             in [{min}, {MAX_ENCODER_COUNTS}]{why}"
        ),
    })
}

/// Sensor settings of one simulated drive.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorConfig {
    /// Encoder counts per turn of the modelled shaft (steering-wheel shaft,
    /// pinion); 0: the exact angle. At most [`MAX_ENCODER_COUNTS`]; on the
    /// steering wheel at least [`min_wheel_encoder_counts`].
    pub encoder_counts: u32,
    /// Current-sensor noise, A rms per sample (0: none).
    pub current_noise_a: f64,
    /// Bandwidth of the drive's velocity estimate, Hz (a first-order
    /// filter on the encoder's differences, like a drive's encoder PLL).
    pub velocity_bandwidth_hz: f64,
    /// Measurement delay, periods (0 or 1): with 1 a read returns the
    /// measurement of the period before (a CAN round trip).
    pub delay_ticks: u32,
}

impl Default for SensorConfig {
    fn default() -> Self {
        SensorConfig {
            encoder_counts: 0,
            current_noise_a: 0.0,
            velocity_bandwidth_hz: 160.0,
            delay_ticks: 0,
        }
    }
}

/// What a sensor reports.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Measured {
    /// When measured (`None` before the first period: measured "now").
    pub at: Option<Nanos>,
    /// Quantized position, rad.
    pub position: f64,
    /// Velocity estimate, rad/s.
    pub velocity: f64,
    /// Noisy current, A.
    pub current: f64,
    /// An auxiliary exact quantity (an optional second sensor).
    pub aux: f64,
}

/// Deterministic noise source.
#[derive(Debug, Clone, Copy)]
pub struct Noise(u64);

impl Noise {
    /// A generator from a non-zero seed.
    pub fn new(seed: u64) -> Noise {
        Noise(seed.max(1))
    }

    fn next_u64(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        self.0 = x;
        x.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Zero mean, unit variance (sum of four uniforms, scaled).
    pub fn unit(&mut self) -> f64 {
        let s = self.uniform() + self.uniform() + self.uniform() + self.uniform();
        // variance of the sum is 4/12; sqrt(3) scales it to 1
        (s - 2.0) * 1.732_050_807_568_877_2
    }
}

/// One drive's sensors.
#[derive(Debug, Clone, Copy)]
pub struct Sensor {
    cfg: SensorConfig,
    q: f64,
    inv_q: f64,
    inv_dt: f64,
    alpha: f64,
    noise: Noise,
    prev_q: Option<f64>,
    velocity: f64,
    now: Measured,
    before: Measured,
}

impl Sensor {
    /// Sensors at period `dt` with noise seed `seed`.
    pub fn new(cfg: SensorConfig, dt: f64, seed: u64) -> Sensor {
        Sensor {
            cfg,
            q: if cfg.encoder_counts == 0 {
                0.0
            } else {
                2.0 * core::f64::consts::PI / cfg.encoder_counts as f64
            },
            inv_q: cfg.encoder_counts as f64 / (2.0 * core::f64::consts::PI),
            inv_dt: 1.0 / dt,
            alpha: 1.0 - libm::exp(-2.0 * core::f64::consts::PI * cfg.velocity_bandwidth_hz * dt),
            noise: Noise::new(seed),
            prev_q: None,
            velocity: 0.0,
            now: Measured::default(),
            before: Measured::default(),
        }
    }

    /// The encoder's reading of `angle`.
    pub fn quantize(&self, angle: f64) -> f64 {
        if self.q > 0.0 {
            // round half away from zero through an integer conversion
            // (exact, and no libm call on the per-tick path)
            let v = angle * self.inv_q;
            let n = (v + if v >= 0.0 { 0.5 } else { -0.5 }) as i64;
            n as f64 * self.q
        } else {
            angle
        }
    }

    /// Measures the true state at time `at`.
    pub fn sample(&mut self, at: Nanos, angle: f64, current: f64) {
        self.sample_with(at, angle, current, 0.0);
    }

    /// Measures the true state and an auxiliary quantity at time `at`.
    pub fn sample_with(&mut self, at: Nanos, angle: f64, current: f64, aux: f64) {
        let p = self.quantize(angle);
        if let Some(prev) = self.prev_q {
            self.velocity += self.alpha * ((p - prev) * self.inv_dt - self.velocity);
        }
        self.prev_q = Some(p);
        let i = if self.cfg.current_noise_a > 0.0 {
            current + self.cfg.current_noise_a * self.noise.unit()
        } else {
            current
        };
        self.before = self.now;
        self.now = Measured {
            at: Some(at),
            position: p,
            velocity: self.velocity,
            current: i,
            aux,
        };
    }

    /// The measurement a read returns (the delayed one with a delay).
    ///
    /// Before the plant has moved (no period sampled yet) the measurement
    /// is the plant at rest, stamped with the time of the read.
    pub fn measured(&self) -> Measured {
        if self.cfg.delay_ticks >= 1 {
            self.before
        } else {
            self.now
        }
    }
}
