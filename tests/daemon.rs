use sbw_hil::{backend::contract::*, backend::*};
use sbw_tests::*;

#[test]
fn explore() {
    let cfg = config_with("");
    let params = preset("passenger");
    let mut s = cfg.sim;
    for x in [&mut s.steering_wheel, &mut s.front_axle] {
        x.sensors.current_noise_a = 0.0;
        x.sensors.encoder_counts = 0;
    }
    for settle in [100, 200, 500, 1000, 2000] {
        let o = ContractOptions {
            period: 1_000_000,
            no_current: 0.0,
            test_torque: 1.0,
            test_voltage: 1.0,
            max_enable_ticks: 10,
            settle_ticks: settle,
        };
        let mk = || {
            sim::SimWheel::new(
                &params,
                cfg.driver.input.clone(),
                cfg.driver.arm,
                s.steering_wheel.drive(),
                1e-3,
            )
            .unwrap()
        };
        match check(mk, &o) {
            Ok(()) => println!("wheel ok"),
            Err(v) => {
                for x in v {
                    println!("{settle} wheel {x:?}")
                }
            }
        }
        let mk = || sim::SimAxle::new(&params, 80.0, 1.0, s.front_axle.drive(), 1e-3).unwrap();
        match check(mk, &o) {
            Ok(()) => println!("axle ok"),
            Err(v) => {
                for x in v {
                    println!("{settle} axle {x:?}")
                }
            }
        }
    }
}
