//! `sbw log ...`: tools for the MCAP logs of `sbw daemon --log` and
//! `sbw sim --log` (docs/logging.md): `recover` rewrites a file cut short
//! (SIGKILL, power loss) into a complete one, `info` summarises a log,
//! `export` writes its streams as CSV, `plot` draws its figures.

use anyhow::{Context, Result};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Arguments of `sbw log`.
#[derive(Debug, clap::Args)]
pub(crate) struct LogArgs {
    #[command(subcommand)]
    what: LogWhat,
}

#[derive(Debug, clap::Subcommand)]
enum LogWhat {
    /// Rewrite every message of the readable chunks of a log cut short
    /// (SIGKILL, power loss), with its schemas, channels, metadata and
    /// attachments, into a complete file with summary and indexes (as
    /// `mcap recover` does).
    Recover {
        /// The damaged (or whole) log.
        input: PathBuf,
        /// The file to write.
        output: PathBuf,
        /// Print the summary as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Duration, channels with message counts and rates, drops, faults and
    /// state changes, and the configuration of a log.
    Info {
        /// The log.
        file: PathBuf,
        /// Print it as JSON.
        #[arg(long)]
        json: bool,
    },
    /// The CDR streams (`/sbw/torque`, `/sbw/angle`, `/sbw/status`) as CSV:
    /// `log_time_ns` then every field in layout order (f64 in the shortest
    /// form that reads back to the same bits).
    Export {
        /// The log.
        file: PathBuf,
        /// CSV (the only format).
        #[arg(long)]
        csv: bool,
        /// The topics (default: the three streams); more than one needs
        /// `--out-dir`.
        #[arg(long, value_delimiter = ',')]
        topics: Vec<String>,
        /// Write `<dir>/<topic's last part>.csv` per topic instead of
        /// stdout.
        #[arg(long, short = 'o')]
        out_dir: Option<PathBuf>,
    },
    /// The figures of `sbw sim --plot` from a log's torque, angle and step
    /// messages: steering angle, feedback torque `tau_demand` and torque
    /// against angle (`torque_angle`), road-wheel and front-axle motor
    /// angles and current (`wheel_sync`), the torque terms (`terms`).
    Plot {
        /// The log.
        file: PathBuf,
        /// The picture: `.png` or `.svg`.
        #[arg(long, short = 'o')]
        out: PathBuf,
        /// `torque_angle`, `wheel_sync` or `terms`.
        #[arg(long, default_value = "torque_angle")]
        figure: String,
    },
}

pub(crate) fn run(a: &LogArgs) -> Result<()> {
    match &a.what {
        LogWhat::Recover {
            input,
            output,
            json,
        } => recover_cmd(input, output, *json),
        LogWhat::Info { file, json } => info_cmd(file, *json),
        LogWhat::Export {
            file,
            csv,
            topics,
            out_dir,
        } => export_cmd(file, *csv, topics, out_dir.as_deref()),
        LogWhat::Plot { file, out, figure } => plot_cmd(file, out, figure),
    }
}

fn read(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| {
        crate::coded(
            crate::exit::RUNTIME,
            format!("cannot read {}: {e}", path.display()),
        )
    })
}

fn create(path: &Path) -> Result<std::fs::File> {
    std::fs::File::create(path).map_err(|e| {
        crate::coded(
            crate::exit::RUNTIME,
            format!("cannot create {}: {e}", path.display()),
        )
    })
}

/// What `recover` found and wrote.
#[derive(Debug, Default, serde::Serialize)]
pub(crate) struct Recovered {
    messages: u64,
    chunks: u64,
    schemas: u64,
    channels: u64,
    metadata: u64,
    attachments: u64,
    /// Per topic.
    counts: BTreeMap<String, u64>,
    /// Why reading stopped before the end of a whole file (`None`: the
    /// input ended with its footer).
    stopped: Option<String>,
}

struct Rewriter<W: std::io::Write + std::io::Seek> {
    w: mcap::Writer<W>,
    /// old schema id -> new id
    schemas: BTreeMap<u16, u16>,
    /// old channel id -> (new id, topic)
    channels: BTreeMap<u16, (u16, String)>,
    out: Recovered,
}

impl<W: std::io::Write + std::io::Seek> Rewriter<W> {
    fn record(&mut self, r: mcap::records::Record<'_>) -> Result<()> {
        use mcap::records::Record;
        match r {
            Record::Schema { header, data } => {
                if let std::collections::btree_map::Entry::Vacant(e) = self.schemas.entry(header.id)
                {
                    e.insert(self.w.add_schema(&header.name, &header.encoding, &data)?);
                    self.out.schemas += 1;
                }
            }
            Record::Channel(c) => {
                if let std::collections::btree_map::Entry::Vacant(e) = self.channels.entry(c.id) {
                    // schema id 0: no schema
                    let schema = if c.schema_id == 0 {
                        0
                    } else {
                        *self.schemas.get(&c.schema_id).with_context(|| {
                            format!("channel {} names unknown schema {}", c.topic, c.schema_id)
                        })?
                    };
                    let id =
                        self.w
                            .add_channel(schema, &c.topic, &c.message_encoding, &c.metadata)?;
                    e.insert((id, c.topic.clone()));
                    self.out.channels += 1;
                }
            }
            Record::Message { header, data } => {
                let (id, topic) = self.channels.get(&header.channel_id).with_context(|| {
                    format!("a message on unknown channel {}", header.channel_id)
                })?;
                let h = mcap::records::MessageHeader {
                    channel_id: *id,
                    ..header
                };
                self.w.write_to_known_channel(&h, &data)?;
                *self.out.counts.entry(topic.clone()).or_default() += 1;
                self.out.messages += 1;
            }
            Record::Metadata(m) => {
                self.w.write_metadata(&m)?;
                self.out.metadata += 1;
            }
            Record::Attachment { header, data, .. } => {
                self.w.attach(&mcap::Attachment {
                    log_time: header.log_time,
                    create_time: header.create_time,
                    name: header.name.clone(),
                    media_type: header.media_type.clone(),
                    data,
                })?;
                self.out.attachments += 1;
            }
            _ => {}
        }
        Ok(())
    }
}

/// Rewrites the readable part of `bytes` into `out`: every top-level
/// schema, channel, metadata and attachment record, and every chunk that
/// decodes whole (a chunk that fails part-way is dropped whole and
/// reading stops there).
pub(crate) fn recover<W: std::io::Write + std::io::Seek>(
    bytes: &[u8],
    out: W,
) -> Result<Recovered> {
    let w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .compression_threads(0)
        .library(format!("sbw {} log recover", env!("CARGO_PKG_VERSION")))
        .create(out)?;
    let mut rw = Rewriter {
        w,
        schemas: BTreeMap::new(),
        channels: BTreeMap::new(),
        out: Recovered::default(),
    };
    let reader = mcap::read::LinearReader::new_with_options(
        bytes,
        mcap::read::Options::IgnoreEndMagic.into(),
    )?;
    let mut footer = false;
    for rec in reader {
        let rec = match rec {
            Ok(r) => r,
            Err(e) => {
                rw.out.stopped = Some(e.to_string());
                break;
            }
        };
        match rec {
            mcap::records::Record::Chunk { header, data } => {
                // the chunk's records, all or none
                let inner: Result<Vec<_>, _> = match mcap::read::ChunkReader::new(header, &data) {
                    Ok(r) => r.collect(),
                    Err(e) => Err(e),
                };
                match inner {
                    Ok(records) => {
                        for r in records {
                            rw.record(r)?;
                        }
                        rw.out.chunks += 1;
                    }
                    Err(e) => {
                        rw.out.stopped = Some(format!("a chunk does not decode: {e}"));
                        break;
                    }
                }
            }
            mcap::records::Record::Footer(_) => footer = true,
            // the summary section repeats schemas and channels
            r => rw.record(r)?,
        }
    }
    if !footer && rw.out.stopped.is_none() {
        rw.out.stopped = Some("the file ends without a footer".into());
    }
    rw.w.finish()?;
    Ok(rw.out)
}

fn recover_cmd(input: &Path, output: &Path, json: bool) -> Result<()> {
    let bytes = read(input)?;
    let f = create(output)?;
    let r = recover(&bytes, std::io::BufWriter::new(f)).map_err(|e| {
        crate::coded(
            crate::exit::BAD_INPUT,
            format!("{}: {e:#}", input.display()),
        )
    })?;
    if json {
        crate::emit(&(serde_json::to_string_pretty(&r)? + "\n"))?;
    } else {
        let mut s = format!(
            "{} -> {}: {} messages in {} chunks, {} channels, {} schemas, {} metadata, {} attachments",
            input.display(),
            output.display(),
            r.messages,
            r.chunks,
            r.channels,
            r.schemas,
            r.metadata,
            r.attachments
        );
        if let Some(why) = &r.stopped {
            s += &format!("; the input ends early ({why})");
        }
        s.push('\n');
        for (t, n) in &r.counts {
            s += &format!("  {t}: {n}\n");
        }
        crate::emit(&s)?;
    }
    Ok(())
}

/// One channel of `sbw log info`.
#[derive(Debug, Default, serde::Serialize)]
struct ChannelInfo {
    schema: String,
    encoding: String,
    messages: u64,
    /// Messages per second of the log's duration.
    rate_hz: f64,
}

/// `sbw log info`'s figures.
#[derive(Debug, Default, serde::Serialize)]
struct Info {
    /// First and last log time, ns, of every channel but the events and
    /// designs (the first design and an event before the first record
    /// have log time 0).
    start_ns: u64,
    end_ns: u64,
    duration_s: f64,
    messages: u64,
    channels: BTreeMap<String, ChannelInfo>,
    /// The last `log_dropped` event's total (0: none): records the log's
    /// queue lost.
    log_dropped: u64,
    drop_events: u64,
    /// `transition` events (`from -> to: reason`).
    state_changes: Vec<serde_json::Value>,
    /// `fault` events.
    faults: Vec<serde_json::Value>,
    retuned: u64,
    overrun_events: u64,
    /// Metadata records (name -> key -> value), the config's TOML left out.
    metadata: BTreeMap<String, BTreeMap<String, String>>,
    attachments: Vec<String>,
    /// Whether the file has its summary section (a clean stop).
    has_summary: bool,
    /// Why reading stopped early, if it did.
    truncated: Option<String>,
}

/// Calls `f` with every message of a log in file order, up to the first
/// record that does not read (a file cut short): that error, if any.
fn each_message(
    bytes: &[u8],
    mut f: impl FnMut(&mcap::Message<'_>) -> Result<()>,
) -> Result<Option<String>> {
    let stream =
        mcap::MessageStream::new_with_options(bytes, mcap::read::Options::IgnoreEndMagic.into())?;
    for m in stream {
        match m {
            Ok(m) => f(&m)?,
            Err(e) => return Ok(Some(e.to_string())),
        }
    }
    Ok(None)
}

fn info(bytes: &[u8]) -> Result<Info> {
    let mut i = Info {
        has_summary: matches!(mcap::Summary::read(bytes), Ok(Some(_))),
        start_ns: u64::MAX,
        ..Info::default()
    };
    let reader = mcap::read::LinearReader::new_with_options(
        bytes,
        mcap::read::Options::IgnoreEndMagic.into(),
    )?;
    for rec in reader {
        match rec {
            Ok(mcap::records::Record::Metadata(m)) => {
                let mut kv = m.metadata.clone();
                kv.remove("config");
                i.metadata.insert(m.name.clone(), kv);
            }
            Ok(mcap::records::Record::Attachment { header, .. }) => {
                i.attachments
                    .push(format!("{} ({})", header.name, header.media_type));
            }
            Ok(_) => {}
            Err(e) => {
                i.truncated = Some(e.to_string());
                break;
            }
        }
    }
    let ended = each_message(bytes, |m| {
        i.messages += 1;
        // the first design and events before the first record carry log
        // time 0: the duration is the span of the per-tick channels
        if m.channel.topic != sbw_hil::log::topic::EVENTS
            && m.channel.topic != sbw_hil::log::topic::DESIGN
        {
            i.start_ns = i.start_ns.min(m.log_time);
            i.end_ns = i.end_ns.max(m.log_time);
        }
        let c = i
            .channels
            .entry(m.channel.topic.clone())
            .or_insert_with(|| ChannelInfo {
                schema: m
                    .channel
                    .schema
                    .as_ref()
                    .map(|s| s.name.clone())
                    .unwrap_or_default(),
                encoding: m.channel.message_encoding.clone(),
                ..ChannelInfo::default()
            });
        c.messages += 1;
        if m.channel.topic == sbw_hil::log::topic::EVENTS {
            let v: serde_json::Value = serde_json::from_slice(&m.data)
                .with_context(|| format!("an event at {} ns is not JSON", m.log_time))?;
            match v["kind"].as_str().unwrap_or("") {
                "transition" => i.state_changes.push(v),
                "fault" => {
                    i.state_changes.push(v.clone());
                    i.faults.push(v);
                }
                "retuned" => i.retuned += 1,
                "overrun" => i.overrun_events += 1,
                // `records_dropped` in logs of format 1
                "log_dropped" | "records_dropped" => {
                    i.drop_events += 1;
                    i.log_dropped = i.log_dropped.max(v["dropped"].as_u64().unwrap_or(0));
                }
                _ => {}
            }
        }
        Ok(())
    })?;
    if let Some(e) = ended {
        i.truncated.get_or_insert(e);
    }
    if i.start_ns > i.end_ns {
        i.start_ns = i.end_ns;
    }
    i.duration_s = i.end_ns.saturating_sub(i.start_ns) as f64 * 1e-9;
    for c in i.channels.values_mut() {
        c.rate_hz = if i.duration_s > 0.0 {
            c.messages as f64 / i.duration_s
        } else {
            0.0
        };
    }
    Ok(i)
}

fn info_cmd(file: &Path, json: bool) -> Result<()> {
    let bytes = read(file)?;
    let i = info(&bytes)
        .map_err(|e| crate::coded(crate::exit::BAD_INPUT, format!("{}: {e:#}", file.display())))?;
    if json {
        return crate::emit(&(serde_json::to_string_pretty(&i)? + "\n"));
    }
    let mut s = format!(
        "{}: {:.3} s, {} messages{}\n",
        file.display(),
        i.duration_s,
        i.messages,
        if i.has_summary {
            ""
        } else {
            " (no summary: not stopped cleanly; `sbw log recover` rewrites it)"
        }
    );
    if let Some(t) = &i.truncated {
        s += &format!("ends early: {t}\n");
    }
    s += "channels:\n";
    for (t, c) in &i.channels {
        s += &format!(
            "  {t:<22} {:>8} msgs {:>9.2} Hz  {} ({})\n",
            c.messages, c.rate_hz, c.schema, c.encoding
        );
    }
    s += &format!(
        "log drops: {} records ({} events); overrun events: {}; tuning changes: {}\n",
        i.log_dropped, i.drop_events, i.overrun_events, i.retuned
    );
    s += &format!("state changes ({}):\n", i.state_changes.len());
    for v in &i.state_changes {
        s += &format!(
            "  tick {}: {} -> {} ({}){}\n",
            v["tick"],
            v["from"].as_str().unwrap_or("?"),
            v["to"].as_str().unwrap_or("?"),
            v["reason"].as_str().unwrap_or(""),
            if v["kind"] == "fault" { " FAULT" } else { "" }
        );
    }
    s += &format!("faults: {}\n", i.faults.len());
    for (name, kv) in &i.metadata {
        s += &format!("{name}:\n");
        for (k, v) in kv {
            let v = if v.len() > 100 {
                format!(
                    "{}... ({} bytes)",
                    v.chars().take(100).collect::<String>(),
                    v.len()
                )
            } else {
                v.clone()
            };
            s += &format!("  {k} = {v}\n");
        }
    }
    for a in &i.attachments {
        s += &format!("attachment: {a}\n");
    }
    crate::emit(&s)
}

/// The layout of a stream topic's CDR.
fn stream_fields(topic: &str) -> Option<&'static [sbw_msg::Field]> {
    use sbw_hil::log::topic;
    use sbw_msg::Message;
    match topic {
        topic::TORQUE => Some(sbw_msg::TorqueSample::FIELDS),
        topic::ANGLE => Some(sbw_msg::AngleSample::FIELDS),
        topic::STATUS => Some(sbw_msg::StatusSample::FIELDS),
        _ => None,
    }
}

/// Walks one CDR message (XCDR1 little-endian, the layout of
/// `sbw_msg::schema`): `f(field, bytes)` for every field in layout order.
/// A message of another layout version than this build's is refused
/// (every stream starts with `version`).
fn cdr_walk(
    fields: &[sbw_msg::Field],
    data: &[u8],
    mut f: impl FnMut(&sbw_msg::Field, &[u8]) -> Result<()>,
) -> Result<()> {
    anyhow::ensure!(
        data.len() >= 4 && data[..4] == sbw_msg::schema::CDR_HEADER,
        "not a little-endian CDR message ({} bytes)",
        data.len()
    );
    let body = &data[4..];
    let mut at = 0usize;
    for fl in fields {
        let align = sbw_msg::schema::cdr_align(fl);
        let start = at.div_ceil(align) * align;
        let b = body
            .get(start..start + fl.size)
            .with_context(|| format!("the message ends before field {}", fl.name))?;
        at = start + fl.size;
        if fl.name == "version" {
            let v = u32::from_le_bytes([b[0], b[1], b[2], b[3]]);
            anyhow::ensure!(
                v == sbw_msg::VERSION,
                "layout version {v}: this sbw reads version {} (docs/telemetry.md)",
                sbw_msg::VERSION
            );
        }
        f(fl, b)?;
    }
    Ok(())
}

fn le_f64(b: &[u8]) -> f64 {
    let mut x = [0u8; 8];
    x.copy_from_slice(&b[..8]);
    f64::from_le_bytes(x)
}

/// One CDR message as CSV cells, in layout order; an `F64Array` is one
/// cell per element (`name[i]` in the header), a byte string one cell (NUL
/// padding cut).
fn cdr_cells(fields: &[sbw_msg::Field], data: &[u8], out: &mut String) -> Result<()> {
    use core::fmt::Write;
    use sbw_msg::Kind;
    cdr_walk(fields, data, |f, b| {
        match f.kind {
            Kind::U32 => write!(out, ",{}", u32::from_le_bytes([b[0], b[1], b[2], b[3]]))?,
            Kind::U64 => {
                let mut x = [0u8; 8];
                x.copy_from_slice(b);
                write!(out, ",{}", u64::from_le_bytes(x))?;
            }
            // Display of f64 is the shortest form that reads back exactly
            Kind::F64 => write!(out, ",{}", le_f64(b))?,
            Kind::F64Array => {
                for i in (0..f.size).step_by(8) {
                    write!(out, ",{}", le_f64(&b[i..]))?;
                }
            }
            Kind::Bytes => {
                let end = b.iter().position(|c| *c == 0).unwrap_or(b.len());
                let s = String::from_utf8_lossy(&b[..end]);
                if s.contains([',', '"', '\n']) {
                    write!(out, ",\"{}\"", s.replace('"', "\"\""))?;
                } else {
                    write!(out, ",{s}")?;
                }
            }
        }
        Ok(())
    })
}

/// The `f64` fields of one CDR message, by name.
fn cdr_f64s(fields: &[sbw_msg::Field], data: &[u8]) -> Result<BTreeMap<&'static str, f64>> {
    let mut m = BTreeMap::new();
    cdr_walk(fields, data, |f, b| {
        if f.kind == sbw_msg::Kind::F64 {
            m.insert(f.name, le_f64(b));
        }
        Ok(())
    })?;
    Ok(m)
}

/// A log's figures as rows, one per `/sbw/torque` message, joined by
/// tick with its `/sbw/angle` message and, where the controller stepped,
/// the step's measured front-axle current (NaN elsewhere). Time is log
/// time from the first message, s. Also whether the file ended early.
fn plot_rows(bytes: &[u8]) -> Result<(Vec<sbw_study::plot::PlotRow>, Option<String>)> {
    use sbw_hil::log::{topic, StepMessage};
    use sbw_msg::{AngleSample, Message, TorqueSample};
    use sbw_study::plot::PlotRow;
    let nan = f64::NAN;
    let mut rows: BTreeMap<u64, PlotRow> = BTreeMap::new();
    let blank = PlotRow {
        t: nan,
        steering_angle: nan,
        steering_torque: nan,
        eps_torque: nan,
        road_wheel_target: nan,
        road_wheel_angle: nan,
        motor_angle: nan,
        motor_current: nan,
        terms: [nan; 6],
    };
    let mut first_ns = None;
    let ended = each_message(bytes, |m| {
        let at = || format!("{} at {} ns", m.channel.topic, m.log_time);
        let tick_of = |fields: &[sbw_msg::Field]| -> Result<u64> {
            let mut tick = 0;
            cdr_walk(fields, &m.data, |f, b| {
                if f.name == "tick" {
                    let mut x = [0u8; 8];
                    x.copy_from_slice(b);
                    tick = u64::from_le_bytes(x);
                }
                Ok(())
            })?;
            Ok(tick)
        };
        match m.channel.topic.as_str() {
            topic::TORQUE => {
                let v = cdr_f64s(TorqueSample::FIELDS, &m.data).with_context(at)?;
                let tick = tick_of(TorqueSample::FIELDS).with_context(at)?;
                let t0 = *first_ns.get_or_insert(m.log_time);
                let r = rows.entry(tick).or_insert(blank);
                r.t = m.log_time.saturating_sub(t0) as f64 * 1e-9;
                // the law in force's total (eq. (24)'s `tau_total` under
                // `paper`)
                r.steering_torque = v["tau_demand"];
                r.terms = [
                    v["tau_map"],
                    v["tau_fm"],
                    v["tau_sm"],
                    v["tau_damp"],
                    v["tau_inertia"],
                    v["tau_total"],
                ];
            }
            topic::ANGLE => {
                let v = cdr_f64s(AngleSample::FIELDS, &m.data).with_context(at)?;
                let tick = tick_of(AngleSample::FIELDS).with_context(at)?;
                let r = rows.entry(tick).or_insert(blank);
                r.steering_angle = v["steering_angle"];
                r.road_wheel_target = v["road_wheel_target"];
                r.road_wheel_angle = v["road_wheel_angle"];
                r.motor_angle = v["axle_motor_angle"];
            }
            topic::STEP => {
                let s: StepMessage = serde_json::from_slice(&m.data).with_context(at)?;
                rows.entry(s.tick).or_insert(blank).motor_current =
                    s.inputs.front_axle.motor_current;
            }
            _ => {}
        }
        Ok(())
    })?;
    // a tick needs its torque message (its time); the rest may be NaN
    let rows: Vec<PlotRow> = rows.into_values().filter(|r| r.t.is_finite()).collect();
    Ok((rows, ended))
}

fn plot_cmd(file: &Path, out: &Path, figure: &str) -> Result<()> {
    use sbw_study::scenario::Figure;
    if !matches!(
        out.extension().and_then(|e| e.to_str()),
        Some("png" | "svg")
    ) {
        return Err(crate::coded(
            crate::exit::USAGE,
            format!("--out: {}: expected a .png or .svg file", out.display()),
        ));
    }
    let fig = match figure {
        "torque_angle" => Figure::TorqueAngle,
        "wheel_sync" => Figure::WheelSync,
        "terms" => Figure::Terms,
        other => {
            return Err(crate::coded(
                crate::exit::USAGE,
                format!("--figure: {other:?}: expected torque_angle, wheel_sync or terms"),
            ))
        }
    };
    let bytes = read(file)?;
    let (rows, ended) = plot_rows(&bytes).with_context(|| file.display().to_string())?;
    if rows.is_empty() {
        return Err(crate::coded(
            crate::exit::BAD_INPUT,
            format!(
                "{}: no {} messages to plot",
                file.display(),
                sbw_hil::log::topic::TORQUE
            ),
        ));
    }
    if let Some(e) = &ended {
        eprintln!(
            "sbw log plot: {}: the file ends early ({e}): plotted up to there",
            file.display()
        );
    }
    let name = file
        .file_stem()
        .map_or_else(|| "log".to_string(), |s| s.to_string_lossy().into_owned());
    let run = sbw_study::plot::PlotRun {
        name: name.clone(),
        eps: false,
        rows,
    };
    let title = format!("{} ({} ticks)", file.display(), run.rows.len());
    sbw_study::plot::plot_runs(
        out,
        &title,
        fig,
        &[run],
        "feedback torque tau_demand (the law's total)",
    )
    .map_err(|e| crate::coded(crate::exit::RUNTIME, e.to_string()))?;
    crate::emit(&format!(
        "{}: {figure} of {}\n",
        out.display(),
        file.display()
    ))
}

fn csv_header(fields: &[sbw_msg::Field]) -> String {
    let mut h = String::from("log_time_ns");
    for f in fields {
        if matches!(f.kind, sbw_msg::Kind::F64Array) {
            for i in 0..f.size / 8 {
                h += &format!(",{}[{i}]", f.name);
            }
        } else {
            h += &format!(",{}", f.name);
        }
    }
    h
}

fn export_cmd(file: &Path, csv: bool, topics: &[String], out_dir: Option<&Path>) -> Result<()> {
    let r = export_rows(file, csv, topics, out_dir);
    // stdout closed by its reader (`| head`): the rows it wanted went out
    let closed_pipe = |e: &anyhow::Error| {
        e.chain().any(|c| {
            c.downcast_ref::<std::io::Error>()
                .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
        })
    };
    match r {
        Err(e) if out_dir.is_none() && closed_pipe(&e) => Ok(()),
        r => r,
    }
}

fn export_rows(file: &Path, csv: bool, topics: &[String], out_dir: Option<&Path>) -> Result<()> {
    use std::io::Write;
    if !csv {
        return Err(crate::coded(
            crate::exit::USAGE,
            "sbw log export: give the format: --csv (the only one)",
        ));
    }
    let topics: Vec<String> = if topics.is_empty() {
        use sbw_hil::log::topic;
        [topic::TORQUE, topic::ANGLE, topic::STATUS]
            .map(String::from)
            .to_vec()
    } else {
        topics.to_vec()
    };
    for t in &topics {
        if stream_fields(t).is_none() {
            return Err(crate::coded(
                crate::exit::BAD_INPUT,
                format!(
                    "--topics: {t:?} is not a CDR stream topic: expected {}, {} or {}",
                    sbw_hil::log::topic::TORQUE,
                    sbw_hil::log::topic::ANGLE,
                    sbw_hil::log::topic::STATUS
                ),
            ));
        }
    }
    if out_dir.is_none() && topics.len() != 1 {
        return Err(crate::coded(
            crate::exit::USAGE,
            format!(
                "--topics: {} topics need --out-dir DIR (one CSV each); stdout takes one",
                topics.len()
            ),
        ));
    }
    let bytes = read(file)?;
    let mut outs: BTreeMap<String, (Box<dyn Write>, &'static [sbw_msg::Field])> = BTreeMap::new();
    for t in &topics {
        let fields = stream_fields(t).unwrap_or_default();
        let mut w: Box<dyn Write> = match out_dir {
            None => Box::new(std::io::BufWriter::new(std::io::stdout().lock())),
            Some(d) => {
                let name = t.rsplit('/').next().unwrap_or(t);
                let p = d.join(format!("{name}.csv"));
                let f = create(&p)?;
                Box::new(std::io::BufWriter::new(f))
            }
        };
        writeln!(w, "{}", csv_header(fields))?;
        outs.insert(t.clone(), (w, fields));
    }
    let stream =
        mcap::MessageStream::new_with_options(&bytes, mcap::read::Options::IgnoreEndMagic.into())?;
    let mut line = String::new();
    for m in stream {
        let m = match m {
            Ok(m) => m,
            Err(e) => {
                eprintln!(
                    "sbw log export: {}: the file ends early ({e}): exported up to there",
                    file.display()
                );
                break;
            }
        };
        if let Some((w, fields)) = outs.get_mut(&m.channel.topic) {
            line.clear();
            line += &m.log_time.to_string();
            cdr_cells(fields, &m.data, &mut line)
                .with_context(|| format!("{} at {} ns", m.channel.topic, m.log_time))?;
            line.push('\n');
            w.write_all(line.as_bytes())?;
        }
    }
    for (_, (mut w, _)) in outs {
        w.flush()?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The rows `sbw log plot` draws from a `sbw sim --log` file against
    /// the run's own records (kept in memory, not read from the log): the
    /// torque terms are the controller's outputs to the bit, the angle
    /// stream's road-wheel target is the controller's, time is one period
    /// behind the record's (wake time against end of period), and nearly
    /// every tick has its step's front-axle current.
    #[test]
    fn a_logs_plot_rows_are_the_runs_records() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let study =
            sbw_study::scenario::Study::load(&root.join("tests/scenarios/step_15.toml")).unwrap();
        for law in [
            sbw_control::Law::Paper,
            sbw_control::Law::RackForce,
            sbw_control::Law::ReferenceModel,
        ] {
            let mut spec = study.runs[0].clone();
            spec.control_base = Some(sbw_control::ControlConfig {
                law,
                ..Default::default()
            });
            plot_rows_match(&spec, &study.dir, law);
        }
    }

    fn plot_rows_match(spec: &sbw_study::scenario::RunSpec, dir: &Path, law: sbw_control::Law) {
        let log =
            std::env::temp_dir().join(format!("sbw-plot-rows-{}-{law:?}.mcap", std::process::id()));
        let out = sbw_study::runner::run_logged(spec, dir, Some(&log)).unwrap();
        let bytes = std::fs::read(&log).unwrap();
        let _ = std::fs::remove_file(&log);
        let (rows, ended) = plot_rows(&bytes).unwrap();
        assert!(ended.is_none());
        assert_eq!(rows.len(), out.records.len());
        let dt = spec.period_ms * 1e-3;
        let mut stepped = 0;
        for (i, (row, rec)) in rows.iter().zip(&out.records).enumerate() {
            let want = sbw_study::plot::PlotRow::of(rec);
            let bits = |a: &[f64; 6]| a.map(f64::to_bits);
            assert_eq!(bits(&row.terms), bits(&want.terms), "tick {i}");
            let demand = match law {
                sbw_control::Law::Paper => rec.control.terms.tau_total,
                sbw_control::Law::RackForce => rec.control.rack_force.tau_total,
                sbw_control::Law::ReferenceModel => rec.control.reference_model.tau_total,
            };
            assert_eq!(row.steering_torque.to_bits(), demand.to_bits(), "tick {i}");
            assert_eq!(
                row.road_wheel_target.to_bits(),
                want.road_wheel_target.to_bits()
            );
            // log time counts from the first tick's wake time, the
            // record's end of period from 0: one period apart
            assert!((row.t - (rec.t - dt)).abs() < 1e-9, "tick {i}");
            if row.motor_current.is_finite() {
                stepped += 1;
            }
        }
        assert!(stepped > rows.len() * 9 / 10, "{stepped} of {}", rows.len());
        // a file cut short plots up to its last whole chunk and says so
        let (cut, ended) = plot_rows(&bytes[..bytes.len() / 2]).unwrap();
        assert!(ended.is_some());
        assert!(!cut.is_empty() && cut.len() < rows.len(), "{}", cut.len());
        // the same rows, but the last, whose angle or step may be in the
        // chunk that was cut (NaN compares by bits)
        let bits = |r: &sbw_study::plot::PlotRow| format!("{r:?}");
        let same = cut[..cut.len() - 1]
            .iter()
            .zip(&rows)
            .all(|(a, b)| bits(a) == bits(b));
        assert!(same, "the cut file's rows differ from the whole file's");
    }

    #[test]
    fn cdr_of_another_layout_version_is_refused() {
        use sbw_msg::{Message, TorqueSample};
        let mut buf = [0u8; 512];
        let n = sbw_msg::schema::encode_cdr(&TorqueSample::default(), &mut buf).unwrap();
        assert!(cdr_f64s(TorqueSample::FIELDS, &buf[..n]).is_ok());
        // the version is the body's first field, after the 4-byte header
        buf[4..8].copy_from_slice(&1u32.to_le_bytes());
        let e = cdr_f64s(TorqueSample::FIELDS, &buf[..n])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("layout version 1")
                && e.contains(&format!("reads version {}", sbw_msg::VERSION)),
            "{e}"
        );
        let mut cells = String::new();
        assert!(cdr_cells(TorqueSample::FIELDS, &buf[..n], &mut cells).is_err());
    }
}
