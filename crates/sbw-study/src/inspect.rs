//! Model inspection for `sbw model`: every subsystem's parameters,
//! continuous and discrete matrices, eigenvalues and steady-state gains, as
//! one serializable report (the JSON schema is documented in
//! `docs/model.md`).

use nalgebra::SMatrix;
use sbw_model::{
    eps::EpsReference,
    motor::SteeringWheel,
    plant::{Operating, RoadWheelPlant},
    Discrete, ParamError, Params, StateSpace,
};
use serde::Serialize;
use std::collections::BTreeMap;

/// State names of the road-wheel plant (the front axle is the first 7).
const PLANT_STATES: [&str; 9] = [
    "motor_angle_rad",
    "motor_rate_rad_s",
    "motor_current_a",
    "rack_position_m",
    "rack_velocity_m_s",
    "road_wheel_angle_rad",
    "road_wheel_rate_rad_s",
    "yaw_rate_rad_s",
    "sideslip_rad",
];

/// A matrix as an array of rows.
pub type Rows = Vec<Vec<f64>>;

/// Converts a fixed-size matrix to rows.
pub fn rows<const R: usize, const C: usize>(m: &SMatrix<f64, R, C>) -> Rows {
    (0..R)
        .map(|i| (0..C).map(|j| m[(i, j)]).collect())
        .collect()
}

/// One subsystem of the report.
#[derive(Debug, Clone, Serialize)]
pub struct Subsystem {
    /// The parameters used, as they appear in the preset (a table of
    /// numbers, which serializes to a JSON object).
    pub params: toml::Value,
    /// State names with units, in matrix order.
    pub states: Vec<&'static str>,
    /// Input names with units, in matrix order.
    pub inputs: Vec<&'static str>,
    /// Continuous state matrix.
    #[serde(rename = "A")]
    pub a: Rows,
    /// Continuous input matrix.
    #[serde(rename = "B")]
    pub b: Rows,
    /// Discrete (ZOH) state matrix at the period.
    #[serde(rename = "Ad")]
    pub ad: Rows,
    /// Discrete (ZOH) input matrix at the period.
    #[serde(rename = "Bd")]
    pub bd: Rows,
    /// Eigenvalues of `A`, `[re, im]`, 1/s.
    pub eigenvalues: Vec<[f64; 2]>,
    /// Named steady-state gains (units in the name's doc, docs/model.md).
    pub steady_state_gain: BTreeMap<&'static str, f64>,
}

/// The whole report.
#[derive(Debug, Clone, Serialize)]
pub struct ModelReport {
    /// Preset name or path.
    pub preset: String,
    /// Vehicle speed, km/h.
    pub speed_kmh: f64,
    /// Road friction.
    pub mu: f64,
    /// Discretization period, ms.
    pub period_ms: f64,
    /// The SBW steering ratio.
    pub steering_ratio: f64,
    /// Subsystems by name.
    pub subsystems: BTreeMap<&'static str, Subsystem>,
}

/// Why a report could not be made.
#[derive(Debug, thiserror::Error)]
pub enum InspectError {
    /// A parameter or operating value is out of range.
    #[error(transparent)]
    Param(#[from] ParamError),
    /// A numerical step failed.
    #[error("{0}")]
    Numeric(&'static str),
    /// The controller design failed.
    #[error("{0}")]
    Design(sbw_control::DesignError),
}

fn to_value<T: Serialize>(t: &T) -> toml::Value {
    toml::Value::try_from(t).unwrap_or(toml::Value::String("unserializable".into()))
}

fn subsystem<const N: usize, const M: usize>(
    params: toml::Value,
    states: &[&'static str],
    inputs: &[&'static str],
    ss: &StateSpace<N, M>,
    d: &Discrete<N, M>,
    eig: Option<[(f64, f64); N]>,
    gains: &[(&'static str, f64)],
) -> Result<Subsystem, InspectError> {
    let eig = eig.ok_or(InspectError::Numeric(
        "eigenvalue iteration did not converge",
    ))?;
    Ok(Subsystem {
        params,
        states: states.to_vec(),
        inputs: inputs.to_vec(),
        a: rows(&ss.a),
        b: rows(&ss.b),
        ad: rows(&d.ad),
        bd: rows(&d.bd),
        eigenvalues: eig.iter().map(|&(r, i)| [r, i]).collect(),
        steady_state_gain: gains.iter().copied().collect(),
    })
}

/// Builds the report for a parameter set at a speed (km/h), friction and
/// period (s).
pub fn model_report(
    preset: &str,
    p: &Params,
    speed_kmh: f64,
    mu: f64,
    dt: f64,
) -> Result<ModelReport, InspectError> {
    p.validate()?;
    ParamError::range("period", dt, 1e-5, 0.1)?;
    let op = Operating {
        speed: sbw_model::kmh_to_ms(speed_kmh),
        mu,
    };
    op.validate()?;
    let disc_err = |_| InspectError::Numeric("discretization failed");
    let mut subsystems = BTreeMap::new();

    // Steering wheel
    let sw = SteeringWheel::new(p.steering_wheel, dt)?;
    let (w_per_v, i_per_v) = p.steering_wheel.steady_state_per_volt();
    subsystems.insert(
        "steering_wheel",
        subsystem(
            to_value(&p.steering_wheel),
            &["angle_rad", "rate_rad_s", "current_a"],
            &["voltage_v", "hand_torque_nm"],
            sw.state_space(),
            sw.discrete(),
            sw.state_space().eigenvalues(),
            &[
                ("rate_per_volt", w_per_v),
                ("current_per_volt", i_per_v),
                ("rate_per_hand_torque", {
                    // V = 0: the shorted winding adds k^2 / R of damping.
                    let m = &p.steering_wheel;
                    m.resistance / (m.resistance * m.damping + m.motor_constant * m.motor_constant)
                }),
                ("stall_torque_nm", p.steering_wheel.stall_torque()),
                (
                    "electrical_time_constant_s",
                    p.steering_wheel.electrical_time_constant(),
                ),
            ],
        )?,
    );

    // Front axle alone
    let fa = p.front_axle.state_space();
    let fad = fa.discretize(dt).map_err(disc_err)?;
    let (wn, zeta) = p.front_axle.rack_mode();
    subsystems.insert(
        "front_axle",
        subsystem(
            to_value(&p.front_axle),
            &PLANT_STATES[..7],
            &["voltage_v", "road_wheel_torque_nm"],
            &fa,
            &fad,
            fa.eigenvalues(),
            &[
                (
                    "road_wheel_per_motor_angle_unloaded",
                    p.front_axle.kinematic_ratio(),
                ),
                (
                    "road_wheel_per_motor_angle_paper_eq9_11",
                    p.front_axle.paper_static_gain(),
                ),
                ("rack_mode_hz", wn / (2.0 * core::f64::consts::PI)),
                ("rack_mode_damping_ratio", zeta),
                ("motor_stall_torque_nm", p.front_axle.motor.stall_torque()),
            ],
        )?,
    );

    // Vehicle
    let vm = p.vehicle.state_space(op.speed);
    let vmd = vm.discretize(dt).map_err(disc_err)?;
    let v = op.speed;
    let mut vgains = vec![
        ("yaw_rate_per_road_wheel_angle", p.vehicle.yaw_rate_gain(v)),
        ("sideslip_per_road_wheel_angle", p.vehicle.sideslip_gain(v)),
        (
            "lateral_acceleration_per_road_wheel_angle",
            v * p.vehicle.yaw_rate_gain(v),
        ),
        (
            "understeer_gradient_rad_per_m_s2",
            p.vehicle.understeer_gradient(),
        ),
    ];
    if let Some(vc) = p.vehicle.characteristic_speed() {
        let name = if p.vehicle.understeer_gradient() > 0.0 {
            "characteristic_speed_kmh"
        } else {
            "critical_speed_kmh"
        };
        vgains.push((name, vc * 3.6));
    }
    subsystems.insert(
        "vehicle",
        subsystem(
            to_value(&p.vehicle),
            &["yaw_rate_rad_s", "sideslip_rad"],
            &["road_wheel_angle_rad"],
            &vm,
            &vmd,
            vm.eigenvalues(),
            &vgains,
        )?,
    );

    // Coupled road-wheel plant
    let plant = RoadWheelPlant::new(p.front_axle, p.vehicle, p.tire, op, dt)?;
    // the tyre's small-slip aligning stiffness: C_f (t_p + t_m) mu for the
    // paper's linear tyre, C_f (t_p + t_m) for the brush tyre
    let mut pg = vec![(
        "aligning_stiffness_nm_per_rad",
        plant.tires().aligning_stiffness(),
    )];
    if let Some(g) = plant.held_motor_gain(true) {
        pg.push(("road_wheel_per_motor_angle_loaded", g));
    }
    if let Some(g) = plant.held_motor_gain(false) {
        pg.push(("road_wheel_per_motor_angle_unloaded", g));
    }
    subsystems.insert(
        "road_wheel_plant",
        subsystem(
            to_value(&p.tire),
            &PLANT_STATES,
            &["voltage_v", "road_wheel_torque_nm"],
            plant.state_space(),
            plant.discrete(),
            plant.state_space().eigenvalues(),
            &pg,
        )?,
    );

    // EPS reference, linearized
    let eps = EpsReference::new(p.eps, p.vehicle, p.tire, op, dt)?;
    let el = eps.linearized();
    let eld = el.discretize(dt).map_err(disc_err)?;
    let mut eg = vec![("assist_gain", p.eps.assist_gain_at(v))];
    if let Some(k) = eps.small_angle_stiffness() {
        eg.push(("driver_torque_per_wheel_angle_assisted_nm_per_rad", k));
        eg.push((
            "driver_torque_per_wheel_angle_assisted_nm_per_deg",
            k * core::f64::consts::PI / 180.0,
        ));
    }
    if let Some(k) = eps.stiffness_with_assist(0.0) {
        eg.push(("driver_torque_per_wheel_angle_unassisted_nm_per_rad", k));
        eg.push((
            "driver_torque_per_wheel_angle_unassisted_nm_per_deg",
            k * core::f64::consts::PI / 180.0,
        ));
    }
    subsystems.insert(
        "eps",
        subsystem(
            to_value(&p.eps),
            &[
                "column_angle_rad",
                "column_rate_rad_s",
                "yaw_rate_rad_s",
                "sideslip_rad",
            ],
            &["wheel_angle_rad", "wheel_rate_rad_s"],
            &el,
            &eld,
            el.eigenvalues(),
            &eg,
        )?,
    );

    Ok(ModelReport {
        preset: preset.to_string(),
        speed_kmh,
        mu,
        period_ms: dt * 1e3,
        steering_ratio: p.steering_ratio,
        subsystems,
    })
}

/// One LQR design for `sbw gains`.
#[derive(Debug, Clone, Serialize)]
pub struct LqrReport {
    /// State names of the design model.
    pub states: Vec<&'static str>,
    /// Discrete design model.
    #[serde(rename = "Ad")]
    pub ad: Rows,
    /// Discrete input matrix.
    #[serde(rename = "Bd")]
    pub bd: Rows,
    /// Bryson state weight.
    #[serde(rename = "Q")]
    pub q: Rows,
    /// Bryson input weight.
    #[serde(rename = "R")]
    pub r: Rows,
    /// Gain, `u = -K x`.
    #[serde(rename = "K")]
    pub k: Rows,
    /// Eigenvalues of `Ad - Bd K`, `[re, im]`.
    pub closed_loop_poles: Vec<[f64; 2]>,
    /// Largest pole modulus.
    pub spectral_radius: f64,
}

/// One Table 4 band for `sbw gains`.
#[derive(Debug, Clone, Serialize)]
pub struct BandReport {
    /// Speed band, km/h.
    pub speed_kmh: [f64; 2],
    /// Steering-angle band, deg.
    pub angle_deg: [f64; 2],
    /// Steering-feel gain.
    pub k_feel: f64,
    /// The paper's printed k_1..k_3 (not used, see docs/control.md).
    pub paper_gains: [f64; 3],
    /// Bryson maximum torque error, Nm.
    pub max_torque_error: f64,
    /// The torque-loop design: `Ad`, `Bd`, `Q`, `R`, `K`, poles.
    #[serde(flatten)]
    pub torque_loop: LqrReport,
    /// Spectral radius of wheel sync around the full plant at 10, 80 and
    /// 120 km/h.
    pub wheel_sync_spectral_radius_on_plant: BTreeMap<String, f64>,
}

/// The `sbw gains` report.
#[derive(Debug, Clone, Serialize)]
pub struct GainsReport {
    /// Preset name or path.
    pub preset: String,
    /// Period, ms.
    pub period_ms: f64,
    /// Table 4 bands.
    pub bands: Vec<BandReport>,
    /// The fixed-gain torque loop ("LQR" without scheduling).
    pub fixed: LqrReport,
    /// The wheel-synchronization design.
    pub wheel_sync: LqrReport,
    /// Wheel sync's road-torque feed-forward: on, its filter's time
    /// constant (s) and its dead band as designed (Nm; resolved from the
    /// preset's rack friction when the configuration does not give it).
    pub wheel_sync_road_torque: RoadTorqueReport,
    /// The `reference_model` law as designed (whichever law is chosen).
    pub reference_model: ReferenceModelReport,
}

/// The `reference_model` law as designed: its road-torque filter and the
/// column friction it renders (the EPS column's less the SBW rack's share).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct ReferenceModelReport {
    /// Road-torque low-pass cut-off, Hz.
    pub road_torque_filter_hz: f64,
    /// Rendered column friction, sliding (Coulomb) level, Nm.
    pub column_friction_coulomb_nm: f64,
    /// Rendered column friction, breakaway (static) level, Nm.
    pub column_friction_stiction_nm: f64,
    /// The preset's EPS column friction before the SBW rack's share is
    /// taken out, sliding / breakaway, Nm.
    pub eps_column_friction_nm: [f64; 2],
}

/// Wheel sync's road-torque feed-forward as designed.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct RoadTorqueReport {
    /// On.
    pub feedforward: bool,
    /// Filter time constant, s.
    pub filter_s: f64,
    /// Dead band, Nm at the road wheels.
    pub deadband_nm: f64,
}

fn lqr_report<const N: usize>(
    states: &[&'static str],
    ad: &SMatrix<f64, N, N>,
    bd: &SMatrix<f64, N, 1>,
    q: &SMatrix<f64, N, N>,
    r: f64,
    k: &SMatrix<f64, 1, N>,
) -> Result<LqrReport, InspectError>
where
    nalgebra::Const<N>: nalgebra::DimSub<nalgebra::U1>,
    nalgebra::DefaultAllocator: nalgebra::allocator::Allocator<
            nalgebra::Const<N>,
            nalgebra::DimDiff<nalgebra::Const<N>, nalgebra::U1>,
        > + nalgebra::allocator::Allocator<nalgebra::DimDiff<nalgebra::Const<N>, nalgebra::U1>>,
{
    let cl = ad - bd * k;
    let poles = sbw_model::linear::eigenvalues(&cl).ok_or(InspectError::Numeric(
        "closed-loop eigenvalues did not converge",
    ))?;
    Ok(LqrReport {
        states: states.to_vec(),
        ad: rows(ad),
        bd: rows(bd),
        q: rows(q),
        r: vec![vec![r]],
        k: rows(k),
        spectral_radius: poles
            .iter()
            .fold(0.0f64, |m, p| m.max(libm::hypot(p.0, p.1))),
        closed_loop_poles: poles.iter().map(|&(a, b)| [a, b]).collect(),
    })
}

fn torque_loop_report(
    g: &sbw_control::torque_loop::TorqueLoopGains,
) -> Result<LqrReport, InspectError> {
    let k = nalgebra::RowVector2::new(g.k_i, -g.k_z);
    lqr_report(
        &["current_error_a", "current_error_integral_a_s"],
        &g.ad,
        &g.bd,
        &g.q,
        g.r[0],
        &k,
    )
}

/// Builds the `sbw gains` report.
pub fn gains_report(
    preset: &str,
    p: &Params,
    cfg: &sbw_control::ControlConfig,
    dt: f64,
) -> Result<GainsReport, InspectError> {
    let c = sbw_control::Controller::new(p, cfg, dt).map_err(|e| match e {
        sbw_control::DesignError::Param(pe) => InspectError::Param(pe),
        _ => InspectError::Design(e),
    })?;
    let ws = c.wheel_sync_design();
    let mut radius = BTreeMap::new();
    for kmh in [10.0, 80.0, 120.0] {
        let plant = RoadWheelPlant::new(
            p.front_axle,
            p.vehicle,
            p.tire,
            Operating {
                speed: sbw_model::kmh_to_ms(kmh),
                mu: 1.0,
            },
            dt,
        )?;
        let cl = sbw_control::wheel_sync::closed_loop_with_plant(ws, plant.discrete(), dt);
        let rho = sbw_control::lqr::spectral_radius(&cl)
            .ok_or(InspectError::Numeric("eigenvalues did not converge"))?;
        radius.insert(format!("{kmh}_kmh"), rho);
    }
    let mut bands = Vec::new();
    for (cell, g) in cfg.schedule.cells.iter().zip(c.torque_loop_designs()) {
        bands.push(BandReport {
            speed_kmh: cell.speed_kmh,
            angle_deg: cell.angle_deg,
            k_feel: cell.k_feel,
            paper_gains: cell.paper_gains,
            max_torque_error: cell.max_torque_error,
            torque_loop: torque_loop_report(g)?,
            wheel_sync_spectral_radius_on_plant: radius.clone(),
        });
    }
    Ok(GainsReport {
        preset: preset.to_string(),
        period_ms: dt * 1e3,
        bands,
        fixed: torque_loop_report(c.fixed_torque_loop_design())?,
        wheel_sync_road_torque: RoadTorqueReport {
            feedforward: ws.road_torque_feedforward,
            filter_s: ws.road_torque_filter_s,
            deadband_nm: ws.road_torque_deadband,
        },
        reference_model: {
            let r = c.design().reference_model_design();
            let f = &r.eps().friction;
            ReferenceModelReport {
                road_torque_filter_hz: r.params().road_torque_filter_hz,
                column_friction_coulomb_nm: f.coulomb,
                column_friction_stiction_nm: f.stiction,
                eps_column_friction_nm: [p.eps.friction.coulomb, p.eps.friction.stiction],
            }
        },
        wheel_sync: lqr_report(
            &[
                PLANT_STATES[0],
                PLANT_STATES[1],
                PLANT_STATES[2],
                PLANT_STATES[3],
                PLANT_STATES[4],
                PLANT_STATES[5],
                PLANT_STATES[6],
                "road_wheel_error_integral_rad_s",
            ],
            &ws.ad,
            &ws.bd,
            &ws.q,
            ws.r[0],
            &ws.k,
        )?,
    })
}
