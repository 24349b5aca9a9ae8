//! What zero-copy buys: one hop between two processes over iceoryx2 (the stage runtime)
//! against the same stage runtime over Unix domain sockets with copies (`--transport uds`) and
//! a hand-written socket exchange with a serialisation buffer, for the 15x15 map and frames of
//! 160x120, 480x480 and 640x480, back to back and at 30 Hz. Prints a Markdown table with the
//! uds / iceoryx2 ratios (docs/benchmarks.md, "Against a copying transport").
//!
//!     cargo build --release --workspace
//!     target/release/cel-bench-transport --json transport.json
//!
//! Within a row the three transports run side by side, their round trips taken in turns
//! (blocks of `--block` back to back, of `--paced-block` at 30 Hz), so that a shared, noisy
//! machine loads them alike; each transport's peer stays up for the whole row.

use cel_benches::hop::{self, HopError, HopPayload, HopTransport, Hops, Link};
use clap::Parser;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    about = "One hop over iceoryx2 (zero-copy) against Unix domain sockets (serialised, copied): \
             one-way latency per payload, back to back and at 30 Hz, with the ratios"
)]
struct Args {
    /// Round trips per transport and row back to back.
    #[arg(long, default_value_t = 2000)]
    round_trips: usize,
    /// Round trips per transport and row at 30 Hz (33.3 ms apart: 300 take 10 s each).
    #[arg(long, default_value_t = 300)]
    paced_round_trips: usize,
    /// Back-to-back round trips a transport takes before the next one's turn.
    #[arg(long, default_value_t = 100)]
    block: usize,
    /// Paced round trips a transport takes before the next one's turn.
    #[arg(long, default_value_t = 25)]
    paced_block: usize,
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

/// Why the benchmark could not run.
#[derive(Debug, thiserror::Error)]
enum BenchError {
    #[error(transparent)]
    Hop(#[from] HopError),
    #[error("{0}")]
    Usage(String),
    #[error("{path}: {detail}")]
    File { path: PathBuf, detail: String },
}

#[derive(serde::Serialize)]
struct Row {
    payload: String,
    bytes: usize,
    pacing: &'static str,
    round_trips: usize,
    /// One way out (the payload), per transport.
    out_us: Vec<TransportHops>,
    /// uds p50 / iceoryx2 p50, and p99 / p99.
    uds_over_iceoryx2_p50: f64,
    uds_over_iceoryx2_p99: f64,
    /// The hand-written socket against iceoryx2 likewise.
    socket_over_iceoryx2_p50: f64,
    socket_over_iceoryx2_p99: f64,
}

#[derive(serde::Serialize)]
struct TransportHops {
    transport: &'static str,
    out: Percentiles,
    /// The reply (a map or a fused state) on its way back.
    back: Percentiles,
}

#[derive(serde::Serialize, Clone, Copy, Default)]
struct Percentiles {
    p50: f64,
    p90: f64,
    p99: f64,
    max: f64,
}

#[derive(serde::Serialize)]
struct Report {
    load_average_before: String,
    load_average_after: String,
    rows: Vec<Row>,
}

fn pct(v: &[u64]) -> Percentiles {
    let p = cel_orchestrator::metrics::percentiles(v, 1e3);
    Percentiles {
        p50: p.p50,
        p90: p.p90,
        p99: p.p99,
        max: p.max,
    }
}

fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|t| t.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_default()
}

/// `n` round trips on each of `links`, taken in turns of `block`, each paced by `gap_us`.
fn interleaved(
    links: &mut [Box<dyn Link>],
    n: usize,
    block: usize,
    gap_us: u64,
) -> Result<Vec<Hops>, HopError> {
    let mut hops = vec![Hops::default(); links.len()];
    let mut k = 0u64;
    let mut done = 0;
    while done < n {
        let take = block.min(n - done);
        for (link, h) in links.iter_mut().zip(hops.iter_mut()) {
            for j in 0..take {
                let (out, back) = link.trip(k + j as u64 + 1)?;
                h.out_ns.push(out);
                h.back_ns.push(back);
                hop::pace(gap_us);
            }
        }
        k += take as u64;
        done += take;
    }
    Ok(hops)
}

fn run(args: &Args) -> Result<(), BenchError> {
    let payloads: Vec<HopPayload> = if args.payload.is_empty() {
        HopPayload::TABLE.to_vec()
    } else {
        args.payload
            .iter()
            .map(|p| HopPayload::parse(p))
            .collect::<Result<_, _>>()?
    };
    if [
        args.round_trips,
        args.paced_round_trips,
        args.block,
        args.paced_block,
    ]
    .contains(&0)
    {
        return Err(BenchError::Usage(
            "--round-trips, --paced-round-trips, --block and --paced-block must be at least 1"
                .into(),
        ));
    }
    let before = load_average();
    println!(
        "One hop, two processes, one message in flight; one-way latency (us) from the \
         sender's stamp (message written) to the receiver's (message usable as its type). \
         iceoryx2 and uds: the stage runtime (uds = `--transport uds`); socket: a hand-written \
         exchange with a serialisation buffer. Load average before: {before}\n"
    );
    println!(
        "| payload | pacing | iceoryx2 p50 | p99 | uds p50 | p99 | uds / iceoryx2 p50 | p99 | socket p50 | p99 |"
    );
    println!("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|");
    let mut rows = Vec::new();
    for payload in payloads {
        for (gap_us, pacing, n, block) in [
            (0u64, "back to back", args.round_trips, args.block),
            (33_333, "30 Hz", args.paced_round_trips, args.paced_block),
        ] {
            let mut links = HopTransport::ALL
                .into_iter()
                .map(|t| hop::open(t, payload))
                .collect::<Result<Vec<_>, _>>()?;
            let hops = interleaved(&mut links, n, block, gap_us)?;
            drop(links);
            let out: Vec<TransportHops> = HopTransport::ALL
                .into_iter()
                .zip(&hops)
                .map(|(t, h)| TransportHops {
                    transport: t.name(),
                    out: pct(&h.out_ns),
                    back: pct(&h.back_ns),
                })
                .collect();
            let (ice, uds, sock) = (out[0].out, out[1].out, out[2].out);
            let ratio = |x: f64, y: f64| if x > 0.0 { y / x } else { 0.0 };
            let row = Row {
                payload: payload.label(),
                bytes: payload.used_bytes(),
                pacing,
                round_trips: n,
                uds_over_iceoryx2_p50: ratio(ice.p50, uds.p50),
                uds_over_iceoryx2_p99: ratio(ice.p99, uds.p99),
                socket_over_iceoryx2_p50: ratio(ice.p50, sock.p50),
                socket_over_iceoryx2_p99: ratio(ice.p99, sock.p99),
                out_us: out,
            };
            println!(
                "| {} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1}x | {:.1}x | {:.1} | {:.1} |",
                row.payload,
                pacing,
                ice.p50,
                ice.p99,
                uds.p50,
                uds.p99,
                row.uds_over_iceoryx2_p50,
                row.uds_over_iceoryx2_p99,
                sock.p50,
                sock.p99
            );
            rows.push(row);
        }
    }
    let after = load_average();
    println!("\nLoad average after: {after}");
    if let Some(path) = &args.json {
        let report = Report {
            load_average_before: before,
            load_average_after: after,
            rows,
        };
        let text = serde_json::to_string_pretty(&report).map_err(|e| BenchError::File {
            path: path.clone(),
            detail: e.to_string(),
        })?;
        std::fs::write(path, text).map_err(|e| BenchError::File {
            path: path.clone(),
            detail: e.to_string(),
        })?;
    }
    Ok(())
}

fn main() -> ExitCode {
    let args = Args::parse();
    let result = match &args.peer {
        Some(socket) => match args.payload.first().map(|p| HopPayload::parse(p)) {
            Some(Err(e)) => Err(e.into()),
            Some(Ok(payload)) => hop::uds_peer(socket, payload).map_err(BenchError::from),
            None => hop::uds_peer(socket, HopPayload::Map).map_err(BenchError::from),
        },
        None => run(&args),
    };
    if let Err(e) = result {
        eprintln!("cel-bench-transport: {e}");
        return ExitCode::from(2);
    }
    ExitCode::SUCCESS
}
