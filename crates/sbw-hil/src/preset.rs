//! Parameter presets: the TOML files under `configs/presets/`, compiled into
//! the binary so that `--preset NAME` works from any directory, and any
//! other TOML file by path.
//!
//! Loading never panics: unknown keys, missing fields, wrong types and
//! out-of-range values are errors naming the file, the key and (for ranges)
//! the value and what is allowed.

use sbw_model::{ParamError, Params};
use std::path::Path;

/// The built-in presets: name and TOML text.
pub const BUILTIN_PRESETS: &[(&str, &str)] = &[
    (
        "passenger",
        include_str!("../../../configs/presets/passenger.toml"),
    ),
    ("paper", include_str!("../../../configs/presets/paper.toml")),
    (
        "paper-printed",
        include_str!("../../../configs/presets/paper-printed.toml"),
    ),
    (
        "passenger-feel",
        include_str!("../../../configs/presets/passenger-feel.toml"),
    ),
];

/// The preset used when none is named.
pub const DEFAULT_PRESET: &str = "passenger";

/// Why a preset did not load.
#[derive(Debug, thiserror::Error)]
pub enum PresetError {
    /// Neither a built-in name nor a readable file.
    #[error("unknown preset `{name}`: not a built-in ({builtins}) and not a readable file: {io}")]
    Unknown {
        /// What was asked for.
        name: String,
        /// The built-in names, comma separated.
        builtins: String,
        /// Why it could not be read as a path.
        io: crate::input::InputError,
    },
    /// The TOML did not parse into the parameter schema (unknown key,
    /// missing field, wrong type). The message names the key and line.
    #[error("{source_name}: {message}")]
    Parse {
        /// File path or `builtin:NAME`.
        source_name: String,
        /// The parser's message, with the key path and location.
        message: String,
    },
    /// A value is out of range.
    #[error("{source_name}: {error}")]
    Invalid {
        /// File path or `builtin:NAME`.
        source_name: String,
        /// The failing field, value and range.
        error: ParamError,
    },
}

/// Parses and validates preset TOML text; `source_name` is used in errors.
pub fn parse_preset(text: &str, source_name: &str) -> Result<Params, PresetError> {
    let params: Params = toml::from_str(text).map_err(|e| PresetError::Parse {
        source_name: source_name.to_string(),
        message: crate::input::toml_error(text, &e),
    })?;
    params.validate().map_err(|error| PresetError::Invalid {
        source_name: source_name.to_string(),
        error,
    })?;
    Ok(params)
}

/// Loads a preset by built-in name or by path to a TOML file.
pub fn load_preset(name_or_path: &str) -> Result<Params, PresetError> {
    if let Some((name, text)) = BUILTIN_PRESETS.iter().find(|(n, _)| *n == name_or_path) {
        return parse_preset(text, &format!("builtin:{name}"));
    }
    let path = Path::new(name_or_path);
    match crate::input::read_text(path) {
        Ok(text) => parse_preset(&text, &path.display().to_string()),
        Err(io) => Err(PresetError::Unknown {
            name: name_or_path.to_string(),
            builtins: BUILTIN_PRESETS
                .iter()
                .map(|(n, _)| *n)
                .collect::<Vec<_>>()
                .join(", "),
            io,
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_builtin_loads_and_validates() {
        for (name, _) in BUILTIN_PRESETS {
            load_preset(name).unwrap_or_else(|e| panic!("{name}: {e}"));
        }
    }

    #[test]
    fn paper_preset_is_table_values() {
        let p = load_preset("paper").unwrap();
        assert_eq!(p.steering_wheel.resistance, 5.64);
        assert_eq!(p.front_axle.motor.resistance, 4.64);
        assert_eq!(p.front_axle.rack_mass, 0.032);
        assert_eq!(p.vehicle.c_f, 40000.0);
        let printed = load_preset("paper-printed").unwrap();
        assert_eq!((printed.vehicle.l_f, printed.vehicle.l_r), (1.4, 1.0));
        assert_eq!((p.vehicle.l_f, p.vehicle.l_r), (1.0, 1.4));
    }

    #[test]
    fn unknown_key_is_named() {
        let text = BUILTIN_PRESETS[0].1.replace("[tire]", "[tire]\ngrip = 3.0");
        let e = parse_preset(&text, "x.toml").unwrap_err().to_string();
        assert!(e.contains("x.toml") && e.contains("grip"), "{e}");
    }

    #[test]
    fn missing_field_is_named() {
        let text = BUILTIN_PRESETS[0].1.replace("rack_mass = 8.0", "");
        let e = parse_preset(&text, "x.toml").unwrap_err().to_string();
        assert!(e.contains("rack_mass"), "{e}");
    }

    #[test]
    fn bad_values_name_field_value_and_range() {
        let cases = [
            (
                "rack_mass = 8.0",
                "rack_mass = -8.0",
                "front_axle.rack_mass",
                "-8",
            ),
            ("mass = 1535.0", "mass = 0.0", "vehicle.mass", "0"),
            (
                "resistance = 0.25",
                "resistance = nan",
                "steering_wheel.resistance",
                "NaN",
            ),
            (
                "inductance = 0.00015",
                "inductance = -1e-3",
                "front_axle.motor.inductance",
                "-0.001",
            ),
            (
                "inertia = 0.045",
                "inertia = inf",
                "steering_wheel.inertia",
                "inf",
            ),
        ];
        for (from, to, field, value) in cases {
            let text = BUILTIN_PRESETS[0].1.replacen(from, to, 1);
            assert_ne!(text, BUILTIN_PRESETS[0].1, "fixture edit {from}");
            let e = parse_preset(&text, "x.toml").unwrap_err().to_string();
            assert!(
                e.contains(field) && e.contains(value) && e.contains("expected"),
                "{e}"
            );
        }
    }

    /// The passenger preset with the dotted `field` set to `v`.
    fn with(field: &str, v: f64) -> String {
        let mut t: toml::Table = toml::from_str(BUILTIN_PRESETS[0].1).unwrap();
        let (path, leaf) = field.rsplit_once('.').map_or(("", field), |(p, l)| (p, l));
        let mut table = &mut t;
        for k in path.split('.').filter(|k| !k.is_empty()) {
            table = table[k].as_table_mut().unwrap_or_else(|| panic!("{field}"));
        }
        assert!(table.contains_key(leaf), "the preset has no `{field}`");
        table.insert(leaf.to_string(), toml::Value::Float(v));
        toml::to_string(&t).unwrap()
    }

    /// Every leaf key of a TOML table, dotted.
    fn leaves(prefix: &str, t: &toml::Table, out: &mut Vec<String>) {
        for (k, v) in t {
            let key = if prefix.is_empty() {
                k.clone()
            } else {
                format!("{prefix}.{k}")
            };
            match v {
                toml::Value::Table(sub) => leaves(&key, sub, out),
                // a selector (`tire.model`), not a number with a range
                toml::Value::String(_) => {}
                _ => out.push(key),
            }
        }
    }

    #[test]
    fn every_parameter_of_every_preset_has_a_bound_and_every_bound_a_parameter() {
        let bounded: Vec<&str> = Params::bounds().map(|b| b.field).collect();
        for (name, text) in BUILTIN_PRESETS {
            let mut keys = Vec::new();
            leaves("", &toml::from_str(text).unwrap(), &mut keys);
            keys.sort();
            let mut want: Vec<String> = bounded.iter().map(|f| f.to_string()).collect();
            want.sort();
            assert_eq!(keys, want, "{name}");
        }
    }

    #[test]
    fn every_parameter_beyond_either_end_of_its_bound_is_refused_by_name() {
        for b in Params::bounds() {
            let below = [b.min.next_down(), b.min - (b.max - b.min)];
            let above = [b.max.next_up(), b.max * 10.0, 1e30];
            for v in below.into_iter().chain(above) {
                let e = parse_preset(&with(b.field, v), "x.toml").unwrap_err();
                let PresetError::Invalid { error, .. } = &e else {
                    panic!("{}: {e}", b.field);
                };
                assert_eq!(error.field, b.field, "{e}");
                assert_eq!(error.value.to_bits(), v.to_bits(), "{e}");
                assert_eq!(
                    error.requirement,
                    sbw_model::Requirement::Range {
                        min: b.min,
                        max: b.max
                    }
                );
                let m = e.to_string();
                assert!(m.contains("x.toml") && m.contains(b.field), "{m}");
            }
            // the ends themselves are in range: whatever else they upset
            // (the total trail), it is not this field
            for v in [b.min, b.max] {
                if let Err(PresetError::Invalid { error, .. }) =
                    parse_preset(&with(b.field, v), "x.toml")
                {
                    assert_ne!(error.field, b.field, "{error}");
                }
            }
        }
    }

    #[test]
    fn the_bounds_table_of_docs_model_md_is_the_codes() {
        let doc = include_str!("../../../docs/model.md");
        let table = doc
            .split("### Plausibility bounds")
            .nth(1)
            .expect("docs/model.md has a Plausibility bounds section");
        let rows: Vec<(String, f64, f64)> = table
            .lines()
            .skip_while(|l| !l.starts_with("| `"))
            .take_while(|l| l.starts_with("| `"))
            .map(|l| {
                let c: Vec<&str> = l.split('|').map(str::trim).collect();
                let num = |s: &str| s.parse::<f64>().unwrap_or_else(|e| panic!("{l}: {e}"));
                (c[1].trim_matches('`').to_string(), num(c[2]), num(c[3]))
            })
            .collect();
        let code: Vec<(String, f64, f64)> = Params::bounds()
            .map(|b| (b.field.to_string(), b.min, b.max))
            .collect();
        assert_eq!(rows, code);
    }
}
