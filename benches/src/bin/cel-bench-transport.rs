//! What zero-copy buys: one hop between two processes over iceoryx2 (the stage runtime)
//! against a Unix domain socket with the message serialised and copied, for the 15x15 map and
//! frames of 160x120, 480x480 and 640x480, back to back and at 30 Hz. Prints a Markdown table
//! with the socket / iceoryx2 ratios (docs/benchmarks.md, "Against a copying transport").
//!
//!     cargo build --release --workspace
//!     target/release/cel-bench-transport --json transport.json

use cel_benches::hop::{self, HopPayload, Hops};
use clap::Parser;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    about = "One hop over iceoryx2 (zero-copy) against a Unix domain socket (serialised, copied): \
             one-way latency per payload, back to back and at 30 Hz, with the ratios"
)]
struct Args {
    /// Round trips per row back to back.
    #[arg(long, default_value_t = 2000)]
    round_trips: usize,
    /// Round trips per row at 30 Hz (33.3 ms apart: 150 take 5 s).
    #[arg(long, default_value_t = 150)]
    paced_round_trips: usize,
    /// Payloads: `map`, `frame:WxH`; default the map and frames of 160x120, 480x480, 640x480.
    #[arg(long, value_delimiter = ',')]
    payload: Vec<String>,
    /// Also write the table as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Internal: run as the socket peer listening on this path.
    #[arg(long, hide = true)]
    peer: Option<PathBuf>,
}

#[derive(serde::Serialize)]
struct Row {
    payload: String,
    bytes: usize,
    pacing: &'static str,
    iceoryx2_us: Percentiles,
    uds_us: Percentiles,
    /// Socket p50 / iceoryx2 p50 (and p99 / p99).
    ratio_p50: f64,
    ratio_p99: f64,
    reply_iceoryx2_us: Percentiles,
    reply_uds_us: Percentiles,
}

#[derive(serde::Serialize, Clone, Copy)]
struct Percentiles {
    p50: f64,
    p99: f64,
}

fn pct(v: &[u64]) -> Percentiles {
    let p = cel_orchestrator::metrics::percentiles(v, 1e3);
    Percentiles {
        p50: p.p50,
        p99: p.p99,
    }
}

fn run(args: &Args) -> Result<(), String> {
    let payloads: Vec<HopPayload> = if args.payload.is_empty() {
        vec![
            HopPayload::Map,
            HopPayload::Frame {
                width: 160,
                height: 120,
            },
            HopPayload::Frame {
                width: 480,
                height: 480,
            },
            HopPayload::Frame {
                width: 640,
                height: 480,
            },
        ]
    } else {
        args.payload
            .iter()
            .map(|p| HopPayload::parse(p))
            .collect::<Result<_, _>>()?
    };
    if args.round_trips == 0 || args.paced_round_trips == 0 {
        return Err("--round-trips and --paced-round-trips must be at least 1".into());
    }
    println!(
        "One hop, two processes, one message in flight; one-way latency (us) from the \
         sender's stamp (message written) to the receiver's (message usable as its type)\n"
    );
    println!(
        "| payload | pacing | iceoryx2 p50 | iceoryx2 p99 | socket p50 | socket p99 | socket / iceoryx2 p50 | p99 |"
    );
    println!("|---|---|---:|---:|---:|---:|---:|---:|");
    let mut rows = Vec::new();
    for payload in payloads {
        for (gap_us, pacing, n) in [
            (0u64, "back to back", args.round_trips),
            (33_333, "30 Hz", args.paced_round_trips),
        ] {
            let iox: Hops = hop::iceoryx(payload, n, gap_us)?;
            let uds: Hops = hop::uds(payload, n, gap_us)?;
            let (a, b) = (pct(&iox.out_ns), pct(&uds.out_ns));
            let ratio = |x: f64, y: f64| if x > 0.0 { y / x } else { 0.0 };
            let row = Row {
                payload: payload.label(),
                bytes: payload.used_bytes(),
                pacing,
                iceoryx2_us: a,
                uds_us: b,
                ratio_p50: ratio(a.p50, b.p50),
                ratio_p99: ratio(a.p99, b.p99),
                reply_iceoryx2_us: pct(&iox.back_ns),
                reply_uds_us: pct(&uds.back_ns),
            };
            println!(
                "| {} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1}x | {:.1}x |",
                row.payload, pacing, a.p50, a.p99, b.p50, b.p99, row.ratio_p50, row.ratio_p99
            );
            rows.push(row);
        }
    }
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&rows).map_err(|e| e.to_string())?;
        std::fs::write(path, text).map_err(|e| format!("{}: {e}", path.display()))?;
    }
    Ok(())
}

fn main() -> ExitCode {
    let args = Args::parse();
    let result = match &args.peer {
        Some(socket) => match args.payload.first().map(|p| HopPayload::parse(p)) {
            Some(Err(e)) => Err(e),
            Some(Ok(payload)) => hop::uds_peer(socket, payload),
            None => hop::uds_peer(socket, HopPayload::Map),
        },
        None => run(&args),
    };
    if let Err(e) = result {
        eprintln!("cel-bench-transport: {e}");
        return ExitCode::from(2);
    }
    ExitCode::SUCCESS
}
