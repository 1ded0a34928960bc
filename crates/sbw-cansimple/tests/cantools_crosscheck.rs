//! Independent cross-check against the official ODrive CANSimple DBC of
//! firmware 0.5.6 (`shared/peers/odrive-cansimple-0.5.6.dbc`), decoded and
//! encoded by Python `cantools`, not by this codec.
//!
//! Direction A: this codec encodes each case; cantools decodes the frame
//! and compares every signal with the value written in the table.
//! Direction B: cantools encodes the table's signals; this codec decodes
//! the frame and must give the case's message.
//!
//! Only 0.5.x can be checked: the DBC is 0.5.6's and there is no 0.6 DBC in
//! the repository (0.6.x rests on `tests/vectors.rs`). The DBC describes
//! nodes 0..=7 only, so the cases use those. Its known slips, and what the
//! check does about them:
//!
//! - `Get_Motor_Error` is declared 32-bit (the firmware sends 64): cantools
//!   sees the low word only; the case with high bits set checks the low
//!   word through cantools and the high word in this file.
//! - The heartbeat's flag bytes are declared as single bits (40, 48, 56,
//!   63): the same bits the firmware can set, so they compare one to one.
//! - Every command is declared 8 bytes; the firmware's `Set_Axis_State` and
//!   `Set_Input_Torque` are 4, so cantools decodes those with
//!   `allow_truncated=True`, and in direction B its 8-byte frames are cut
//!   to the codec's length after checking the bytes cut off are zero.
//! - There is no `Estop` (0x02) message in the DBC: checked as absent.
//! - `Set_Input_Vel` has its units swapped: not modelled by the codec.
//!
//! The Python comes from `scripts/python-env` (a venv in `target/py-venv`
//! with the pinned cantools), which this test runs itself; if that fails
//! the test fails, saying why.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use sbw_cansimple::{
    decode, encode, payload_len, AxisState, ControlMode, ErrorReport, Firmware, Frame,
    HeartbeatFlags, InputMode, Message,
};

#[derive(Clone, Copy)]
enum V {
    I(u64),
    F(f64),
}

struct Case {
    node: u8,
    msg: Message,
    /// The DBC's message name without the `AxisN_` prefix.
    name: &'static str,
    /// The DBC's signals as cantools must see them.
    signals: Vec<(&'static str, V)>,
    /// Whether cantools can produce this frame (direction B): not when the
    /// DBC cannot express a field (the 64-bit motor error's high word).
    reverse: bool,
}

fn f(x: f32) -> V {
    V::F(f64::from(x))
}

fn cases() -> Vec<Case> {
    use V::I;
    let hb = |node, axis_error, state: AxisState, m, e, c, t| Case {
        node,
        msg: Message::Heartbeat {
            axis_error,
            axis_state: state,
            flags: HeartbeatFlags::V05 {
                motor_error: m,
                encoder_error: e,
                controller_error: c,
                trajectory_done: t,
            },
        },
        name: "Heartbeat",
        signals: vec![
            ("Axis_Error", I(u64::from(axis_error))),
            ("Axis_State", I(u64::from(state.to_u8()))),
            ("Motor_Error_Flag", I(u64::from(m))),
            ("Encoder_Error_Flag", I(u64::from(e))),
            ("Controller_Error_Flag", I(u64::from(c))),
            ("Trajectory_Done_Flag", I(u64::from(t))),
        ],
        reverse: true,
    };
    vec![
        hb(0, 0, AxisState::Idle, false, false, false, false),
        hb(
            1,
            0x800,
            AxisState::ClosedLoopControl,
            true,
            false,
            true,
            true,
        ),
        hb(
            7,
            0x4_0000,
            AxisState::EncoderHallPhaseCalibration,
            false,
            true,
            false,
            true,
        ),
        hb(3, 0x200, AxisState::Other(5), true, true, true, false),
        Case {
            node: 2,
            msg: Message::Error(ErrorReport::Motor {
                motor_error: 0x1000,
            }),
            name: "Get_Motor_Error",
            signals: vec![("Motor_Error", I(0x1000))],
            reverse: true,
        },
        Case {
            // UNKNOWN_GAINS (1 << 33): above the DBC's 32 bits.
            node: 2,
            msg: Message::Error(ErrorReport::Motor {
                motor_error: (1 << 33) | 0x10,
            }),
            name: "Get_Motor_Error",
            signals: vec![("Motor_Error", I(0x10))],
            reverse: false,
        },
        Case {
            node: 4,
            msg: Message::SetAxisState(AxisState::ClosedLoopControl),
            name: "Set_Axis_State",
            signals: vec![("Axis_Requested_State", I(8))],
            reverse: true,
        },
        Case {
            node: 4,
            msg: Message::SetAxisState(AxisState::Idle),
            name: "Set_Axis_State",
            signals: vec![("Axis_Requested_State", I(1))],
            reverse: true,
        },
        Case {
            node: 0,
            msg: Message::EncoderEstimates {
                pos_turns: -12.345_678,
                vel_turns_s: 3.0e-7,
            },
            name: "Get_Encoder_Estimates",
            signals: vec![
                ("Pos_Estimate", f(-12.345_678)),
                ("Vel_Estimate", f(3.0e-7)),
            ],
            reverse: true,
        },
        Case {
            node: 5,
            msg: Message::SetControllerMode {
                control: ControlMode::Torque,
                input: InputMode::TorqueRamp,
            },
            name: "Set_Controller_Mode",
            signals: vec![("Control_Mode", I(1)), ("Input_Mode", I(6))],
            reverse: true,
        },
        Case {
            node: 5,
            msg: Message::SetControllerMode {
                control: ControlMode::Position,
                input: InputMode::Tuning,
            },
            name: "Set_Controller_Mode",
            signals: vec![("Control_Mode", I(3)), ("Input_Mode", I(8))],
            reverse: true,
        },
        Case {
            node: 1,
            msg: Message::SetInputPos {
                pos_turns: 0.75,
                vel_ff_turns_s: 1.5,
                torque_ff_nm: -0.25,
            },
            name: "Set_Input_Pos",
            signals: vec![
                ("Input_Pos", f(0.75)),
                ("Vel_FF", V::F(1500.0 * 0.001)),
                ("Torque_FF", V::F(-250.0 * 0.001)),
            ],
            reverse: true,
        },
        Case {
            node: 6,
            msg: Message::SetInputPos {
                pos_turns: -1000.5,
                vel_ff_turns_s: 32.767,
                torque_ff_nm: -32.768,
            },
            name: "Set_Input_Pos",
            signals: vec![
                ("Input_Pos", f(-1000.5)),
                ("Vel_FF", V::F(32767.0 * 0.001)),
                ("Torque_FF", V::F(-32768.0 * 0.001)),
            ],
            reverse: true,
        },
        Case {
            node: 1,
            msg: Message::SetInputTorque {
                torque_nm: 0.123_456_7,
            },
            name: "Set_Input_Torque",
            signals: vec![("Input_Torque", f(0.123_456_7))],
            reverse: true,
        },
        Case {
            node: 2,
            msg: Message::SetLimits {
                vel_limit_turns_s: 20.0,
                current_limit_a: 10.5,
            },
            name: "Set_Limits",
            signals: vec![("Velocity_Limit", f(20.0)), ("Current_Limit", f(10.5))],
            reverse: true,
        },
        Case {
            node: 3,
            msg: Message::Iq {
                setpoint_a: 4.25,
                measured_a: -0.062_5,
            },
            name: "Get_Iq",
            signals: vec![("Iq_Setpoint", f(4.25)), ("Iq_Measured", f(-0.062_5))],
            reverse: true,
        },
        Case {
            node: 0,
            msg: Message::BusVoltageCurrent {
                voltage_v: 24.1,
                current_a: -1.75,
            },
            name: "Get_Bus_Voltage_Current",
            signals: vec![("Bus_Voltage", f(24.1)), ("Bus_Current", f(-1.75))],
            reverse: true,
        },
        Case {
            node: 7,
            msg: Message::ClearErrors,
            name: "Clear_Errors",
            signals: vec![],
            reverse: true,
        },
    ]
}

fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn hex(bytes: &[u8]) -> String {
    if bytes.is_empty() {
        return "-".into();
    }
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn unhex(s: &str) -> Vec<u8> {
    if s == "-" {
        return Vec::new();
    }
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).expect("hex from cantools"))
        .collect()
}

fn signals(list: &[(&str, V)]) -> String {
    if list.is_empty() {
        return "-".into();
    }
    let items: Vec<String> = list
        .iter()
        .map(|(n, v)| match v {
            V::I(i) => format!("{n}={i}"),
            // Debug prints the shortest digits that read back to the same f64.
            V::F(x) => format!("{n}={x:?}"),
        })
        .collect();
    items.join(";")
}

/// Equal, the i16 x 0.001 feed-forwards within half a step (plus f32
/// rounding), every other field exactly.
fn same(a: &Message, b: &Message) -> bool {
    match (a, b) {
        (
            Message::SetInputPos {
                pos_turns: p1,
                vel_ff_turns_s: v1,
                torque_ff_nm: t1,
            },
            Message::SetInputPos {
                pos_turns: p2,
                vel_ff_turns_s: v2,
                torque_ff_nm: t2,
            },
        ) => p1 == p2 && (v1 - v2).abs() <= 0.000_504 && (t1 - t2).abs() <= 0.000_504,
        _ => a == b,
    }
}

fn dbc_name(node: u8, name: &str) -> String {
    format!("Axis{node}_{name}")
}

#[test]
fn v05_frames_agree_with_the_official_dbc_through_cantools() {
    // the official file, kept in the repository (tests/can/peers/README.md)
    let dbc = workspace_root().join("tests/can/peers/odrive-cansimple-0.5.6.dbc");
    assert!(dbc.is_file(), "the DBC is missing: {}", dbc.display());
    let fw = Firmware::V05;
    let cases = cases();

    let mut requests = String::new();
    let mut frames = Vec::new();
    for (i, c) in cases.iter().enumerate() {
        let frame = encode(fw, c.node, &c.msg).unwrap();
        let name = dbc_name(c.node, c.name);
        requests += &format!(
            "A {i} {:03x} {} {name} {}\n",
            frame.id,
            hex(frame.payload()),
            signals(&c.signals)
        );
        if c.reverse {
            requests += &format!("B {i} {:03x} {name} {}\n", frame.id, signals(&c.signals));
        }
        frames.push(frame);
    }
    // Estop is not in the 0.5.6 DBC (a known gap, not a codec error).
    let estop = encode(fw, 1, &Message::Estop).unwrap();
    requests += &format!("X estop {:03x}\n", estop.id);

    let mut child = Command::new(sbw_tests::python())
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/cantools_check.py"))
        .arg(&dbc)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start the cantools checker");
    child
        .stdin
        .take()
        .unwrap()
        .write_all(requests.as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "cantools disagrees with the codec ({}):\n{stdout}\nstderr:\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );

    let mut checked_a = 0;
    let mut checked_b = 0;
    let mut estop_absent = false;
    for line in stdout.lines() {
        let parts: Vec<&str> = line.split_whitespace().collect();
        match parts.as_slice() {
            ["A", _, "ok"] => checked_a += 1,
            ["B", idx, data] => {
                let c = &cases[idx.parse::<usize>().unwrap()];
                let mut bytes = unhex(data);
                let want_len = usize::from(payload_len(fw, c.msg.cmd()).unwrap());
                // The DBC declares 8 bytes where the firmware uses 4.
                assert!(
                    bytes.iter().skip(want_len).all(|&b| b == 0),
                    "{}: cantools put data past byte {want_len}: {data}",
                    c.name
                );
                bytes.truncate(want_len);
                let ours = frames[idx.parse::<usize>().unwrap()];
                assert_eq!(
                    bytes,
                    ours.payload(),
                    "{}: cantools and codec bytes",
                    c.name
                );
                let frame = Frame::new(ours.id, &bytes).unwrap();
                let (node, msg) = decode(fw, &frame)
                    .unwrap_or_else(|e| panic!("{}: cantools frame {data}: {e}", c.name));
                assert_eq!(node, c.node, "{}", c.name);
                assert!(
                    same(&msg, &c.msg),
                    "{}: cantools frame {data}: {msg:?}",
                    c.name
                );
                checked_b += 1;
            }
            ["X", "estop", "absent"] => estop_absent = true,
            _ => panic!("unexpected answer from the cantools checker: {line}"),
        }
    }
    assert_eq!(
        checked_a,
        cases.len(),
        "every case decoded by cantools:\n{stdout}"
    );
    assert_eq!(
        checked_b,
        cases.iter().filter(|c| c.reverse).count(),
        "{stdout}"
    );
    assert!(
        estop_absent,
        "the 0.5.6 DBC now has an Estop message? {stdout}"
    );

    // The 64-bit motor error's high word, which the DBC cannot see.
    let high = cases
        .iter()
        .zip(&frames)
        .find(|(c, _)| !c.reverse)
        .unwrap()
        .1;
    assert_eq!(high.payload()[4..], [0x02, 0, 0, 0]);
}

#[test]
fn the_kept_dbc_is_the_workplace_copy_byte_for_byte() {
    let kept = workspace_root().join("tests/can/peers/odrive-cansimple-0.5.6.dbc");
    let shared = workspace_root().join("../shared/peers/odrive-cansimple-0.5.6.dbc");
    let kept = std::fs::read(&kept).unwrap_or_else(|e| panic!("{}: {e}", kept.display()));
    match std::fs::read(&shared) {
        Ok(s) => assert!(
            s == kept,
            "tests/can/peers differs from {}",
            shared.display()
        ),
        Err(e) => {
            use std::io::Write;
            // not silent: say what was not compared
            let _ = writeln!(
                std::io::stderr().lock(),
                "NOTE: {} not readable ({e}): the kept DBC was not compared with it",
                shared.display()
            );
        }
    }
}
