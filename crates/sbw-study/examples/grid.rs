//! scratch
use sbw_hil::backend::sim::driver::Profile;
use sbw_study::sim::{SimOptions, Simulation};
fn main() {
    let p = sbw_hil::load_preset("passenger").unwrap();
    for (counts, sdelay, gear, odelay) in [(0u32, 0u32, 18.0, 0u8), (147456, 0, 18.0, 0), (147456, 1, 18.0, 1), (147456, 1, 18.0, 0), (8192, 1, 1.0, 1), (8192, 0, 1.0, 0), (294912, 1, 36.0, 1)] {
        let mut cfg = sbw_control::ControlConfig::default();
        cfg.observer.encoder_gear_ratio = gear;
        cfg.observer.delay_ticks = odelay;
        let mut o = SimOptions::new(80.0, 1.0, 1e-3);
        o.sensors.front_axle.sensors.encoder_counts = counts;
        o.sensors.front_axle.sensors.delay_ticks = sdelay;
        let prof = Profile::Sine { amplitude_deg: 45.0, frequency_hz: 0.5, start_s: 0.0, fade_s: 0.5 };
        let mut sim = Simulation::new(&p, &cfg, prof, o).unwrap();
        let recs = sim.run(10000).unwrap();
        let mut e2 = 0.0; let mut est2 = 0.0; let mut sat = 0;
        for r in &recs[200..] {
            let e = r.road.road_wheel_angle - r.control.road_wheel_target; e2 += e*e;
            let es = r.control.estimate.road_wheel_angle - r.road.road_wheel_angle; est2 += es*es;
            if r.control.wheel_sync_saturated { sat += 1; }
        }
        let n = (recs.len()-200) as f64;
        println!("counts {counts} sdelay {sdelay} gear {gear} odelay {odelay}: track rms {:.4} deg, est rms {:.4} deg, sat {sat}", (e2/n).sqrt().to_degrees(), (est2/n).sqrt().to_degrees());
    }
}
