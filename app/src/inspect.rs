//! `evrecon inspect`: what a recording holds.

use evrecon_core::events::{DecodeStats, EventBatch};
use serde::Serialize;

use crate::cli::InspectArgs;
use crate::progress;

/// Everything `inspect` reports.
#[derive(Debug, Serialize)]
struct Summary {
    file: String,
    format: String,
    width: Option<u16>,
    height: Option<u16>,
    events: u64,
    t_first_us: Option<i64>,
    t_last_us: Option<i64>,
    duration_us: Option<i64>,
    on: u64,
    off: u64,
    event_rate_per_s: Option<f64>,
    x_range: Option<[u16; 2]>,
    y_range: Option<[u16; 2]>,
    dropped: DecodeStats,
    /// Where the file is cut off (a recording that ends inside a record or packet), if it is.
    truncated: Option<String>,
    metadata: Vec<(String, String)>,
}

/// Entry point of `evrecon inspect`: decodes the whole stream once and prints the summary.
pub fn inspect(args: InspectArgs, quiet: bool) -> anyhow::Result<()> {
    let mut stream = args.input.open()?;
    let bar = progress::counter(quiet || args.json, "events");
    let mut batch = EventBatch::default();
    let (mut n, mut on) = (0u64, 0u64);
    let (mut t_first, mut t_last) = (None, None);
    let (mut xr, mut yr) = ([u16::MAX, 0], [u16::MAX, 0]);
    while stream.next_batch(&mut batch)? {
        if t_first.is_none() {
            t_first = batch.t.first().copied();
        }
        t_last = batch.t.last().copied().max(t_last);
        n += batch.len() as u64;
        on += batch.p.iter().map(|&p| p as u64).sum::<u64>();
        for (&x, &y) in batch.x.iter().zip(&batch.y) {
            xr = [xr[0].min(x), xr[1].max(x)];
            yr = [yr[0].min(y), yr[1].max(y)];
        }
        bar.set_position(n);
    }
    bar.finish_and_clear();
    let info = stream.info().clone();
    let duration = t_first.zip(t_last).map(|(a, b)| b - a);
    let summary = Summary {
        file: info.path.display().to_string(),
        format: info.format.name().to_string(),
        width: info.geometry.map(|g| g.width),
        height: info.geometry.map(|g| g.height),
        events: n,
        t_first_us: t_first,
        t_last_us: t_last,
        duration_us: duration,
        on,
        off: n - on,
        event_rate_per_s: duration.filter(|&d| d > 0).map(|d| n as f64 / (d as f64 * 1e-6)),
        x_range: (n > 0).then_some(xr),
        y_range: (n > 0).then_some(yr),
        dropped: stream.stats(),
        truncated: stream.truncation().map(str::to_string),
        metadata: info.metadata,
    };
    if args.json {
        println!("{}", serde_json::to_string(&summary)?);
        return Ok(());
    }
    if quiet {
        return Ok(());
    }
    let opt = |v: Option<i64>| v.map_or("-".to_string(), |v| v.to_string());
    println!("file        {}", summary.file);
    println!("format      {}", summary.format);
    match info.geometry {
        Some(g) => println!("sensor      {} x {}", g.width, g.height),
        None => println!("sensor      unknown (the file does not say; pass --sensor WxH)"),
    }
    println!("events      {}", summary.events);
    println!("t_first_us  {}", opt(summary.t_first_us));
    println!("t_last_us   {}", opt(summary.t_last_us));
    println!("duration    {}", summary.duration_us.map_or("-".into(), |d| format!("{:.6} s", d as f64 * 1e-6)));
    println!("on / off    {} / {}", summary.on, summary.off);
    if let Some(r) = summary.event_rate_per_s {
        println!("event rate  {:.3} M events/s", r * 1e-6);
    }
    if let (Some(x), Some(y)) = (summary.x_range, summary.y_range) {
        println!("x range     {}..={}", x[0], x[1]);
        println!("y range     {}..={}", y[0], y[1]);
    }
    let d = summary.dropped;
    println!(
        "skipped     {} outside sensor, {} corrupt words, {} before first time, {} out of order (kept), {} other records",
        d.outside_sensor, d.corrupt_words, d.before_first_time, d.out_of_order, d.other_records
    );
    if let Some(t) = &summary.truncated {
        println!("cut off     {t} (the events before the cut are counted; --strict makes it an error)");
    }
    for (k, v) in &summary.metadata {
        println!("header      {k}: {v}");
    }
    Ok(())
}
