//! Transport benchmark between two processes over the project's own iceoryx2 services (`wire`):
//! transitions/s and one-way latency (p50/p99) actor → learner for batches of 1, 16, 64 and 256 Hopper
//! rows, and the time to broadcast the 3 × 64 SAC policy's weights.
//!
//! Run: `cargo bench -p prc-common --bench transport`. The bench starts itself a second time as the
//! receiving process. Throughput phases flood (publishers retry until delivered: nothing is dropped);
//! latency phases send one message every 200 µs to a busy-polling receiver. The send time travels in the
//! header's `actor_env_steps` field as CLOCK_MONOTONIC nanoseconds, the same clock in both processes.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use prc_common::nets::{Hidden, MlpSpec, Output};
use prc_common::wire::{BatchHeader, RowLayout, WeightsHeader, Wire};

const BATCHES: [usize; 4] = [1, 16, 64, 256];
const LATENCY_MESSAGES: usize = 2000;
const HELLO: u64 = u64::MAX;

fn now_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes the struct we pass.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

fn flood_messages(rows: usize) -> usize {
    (2_000_000 / rows).clamp(2_000, 200_000)
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

fn receiver(run_id: &str) {
    let wire = Wire::new(run_id, "bench-receiver").unwrap();
    let sub = wire.transition_subscriber().unwrap();
    let weights = wire.weights_subscriber().unwrap();
    let mut announced = false;
    let layout = RowLayout::new(11, 3);
    for &rows in &BATCHES {
        for phase in ["flood", "latency"] {
            let n = if phase == "flood" {
                flood_messages(rows)
            } else {
                LATENCY_MESSAGES
            };
            let mut lat = Vec::with_capacity(n);
            let (mut got, mut first_send, mut last_recv, mut checksum) = (0usize, 0u64, 0u64, 0f64);
            while got < n {
                let Some(m) = sub.receive().unwrap() else {
                    std::hint::spin_loop();
                    continue;
                };
                let h = *m.user_header();
                if h.seq == HELLO {
                    if !announced {
                        println!("ready");
                        announced = true;
                    }
                    continue;
                }
                let t = now_ns();
                if got == 0 {
                    first_send = h.actor_env_steps;
                }
                last_recv = t;
                lat.push((t - h.actor_env_steps) as f64 / 1000.0);
                // Touch the data as a learner would (read every row's reward).
                for row in m.payload().chunks_exact(layout.stride()) {
                    checksum += row[layout.reward()] as f64;
                }
                got += 1;
            }
            let secs = (last_recv - first_send) as f64 / 1e9;
            println!(
                "{phase} {rows} {:.0} {:.2} {:.2} {checksum}",
                (n * rows) as f64 / secs,
                percentile(&mut lat, 0.5),
                percentile(&mut lat, 0.99)
            );
        }
    }
    // Weights: wait for the last version, report one-way latency of the newest sample seen each time.
    let mut lat = vec![];
    loop {
        if let Some(w) = weights.receive().unwrap() {
            let h = *w.user_header();
            lat.push((now_ns() - h.num_params) as f64 / 1000.0);
            if h.version == 1000 {
                break;
            }
        }
    }
    println!(
        "weights {:.2} {:.2}",
        percentile(&mut lat, 0.5),
        percentile(&mut lat, 0.99)
    );
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if let Some(i) = args.iter().position(|a| a == "--receiver") {
        receiver(&args[i + 1]);
        return;
    }
    let run_id = format!("transport-bench-{}", std::process::id());
    let mut child = Command::new(std::env::current_exe().unwrap())
        .args(["--receiver", &run_id])
        .stdout(Stdio::piped())
        .spawn()
        .expect("start the receiving process");
    // The receiver's report lines, read on a helper thread so that the sender never blocks on them.
    let (tx, rx) = std::sync::mpsc::channel::<String>();
    let stdout = child.stdout.take().unwrap();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    let wire = Wire::new(&run_id, "bench-sender").unwrap();
    let layout = RowLayout::new(11, 3);
    let stride = layout.stride();
    let publisher = wire.transition_publisher(256 * stride).unwrap();
    let spec = MlpSpec::new(11, &[64, 64, 64], 6, Hidden::Relu, Output::Linear);
    let weights = wire.weights_publisher(spec.num_params()).unwrap();

    let send = |rows: usize, seq: u64| {
        let mut s = publisher.loan_slice_uninit(rows * stride).unwrap();
        for (i, v) in s.payload_mut().iter_mut().enumerate() {
            v.write(i as f32);
        }
        *s.user_header_mut() = BatchHeader {
            seq,
            rows: rows as u32,
            stride: stride as u32,
            actor_env_steps: now_ns(),
            ..Default::default()
        };
        // SAFETY: every element was written above.
        unsafe { s.assume_init() }.send().unwrap();
    };
    // Handshake: hello messages until the receiver, connected, prints "ready".
    loop {
        send(0, HELLO);
        std::thread::sleep(Duration::from_millis(5));
        if rx.try_recv().is_ok_and(|line| line == "ready") {
            break;
        }
    }
    println!(
        "transitions actor → learner, two processes, Hopper rows of {} bytes",
        stride * 4
    );
    println!(
        "{:>6} {:>16} {:>16} {:>12} {:>12}",
        "rows", "transitions/s", "messages/s", "p50 µs", "p99 µs"
    );
    let mut figures = serde_json::Map::new();
    for &rows in &BATCHES {
        for (i, _) in (0..flood_messages(rows)).enumerate() {
            send(rows, i as u64 + 1);
        }
        for i in 0..LATENCY_MESSAGES {
            let t = Instant::now();
            send(rows, i as u64 + 1);
            while t.elapsed() < Duration::from_micros(200) {
                std::hint::spin_loop();
            }
        }
        let flood: Vec<String> = rx.recv().unwrap().split(' ').map(String::from).collect();
        let latency: Vec<String> = rx.recv().unwrap().split(' ').map(String::from).collect();
        let tps: f64 = flood[2].parse().unwrap();
        println!(
            "{rows:>6} {tps:>16.0} {:>16.0} {:>12} {:>12}",
            tps / rows as f64,
            latency[3],
            latency[4]
        );
        figures.insert(format!("transitions_per_second_{rows}_rows"), tps.into());
        figures.insert(
            format!("p99_us_{rows}_rows"),
            latency[4].parse::<f64>().unwrap_or(f64::NAN).into(),
        );
    }
    // Weights broadcast: loan, copy the flat vector, send (history 1, newest wins).
    let flat: Vec<f32> = (0..spec.num_params()).map(|i| i as f32 * 1e-4).collect();
    let mut publish_us = vec![];
    for version in 1..=1000u64 {
        let t = Instant::now();
        let mut s = weights.loan_slice_uninit(flat.len()).unwrap();
        for (d, v) in s.payload_mut().iter_mut().zip(&flat) {
            d.write(*v);
        }
        // The send time rides in num_params for this benchmark.
        *s.user_header_mut() = WeightsHeader {
            version,
            num_params: now_ns(),
        };
        // SAFETY: every element was written above.
        unsafe { s.assume_init() }.send().unwrap();
        publish_us.push(t.elapsed().as_secs_f64() * 1e6);
        std::thread::sleep(Duration::from_micros(300));
    }
    let w: Vec<String> = rx.recv().unwrap().split(' ').map(String::from).collect();
    println!(
        "weights broadcast of the 3 × 64 SAC policy ({} floats, {} KiB): publish p50 {:.2} µs, p99 {:.2} µs; one-way p50 {} µs, p99 {} µs",
        flat.len(),
        flat.len() * 4 / 1024,
        percentile(&mut publish_us, 0.5),
        percentile(&mut publish_us, 0.99),
        w[1],
        w[2]
    );
    let _ = child.wait();
    // The one JSON line runs and machines are compared by.
    figures.insert("bench".into(), "transport".into());
    figures.insert(
        "weights_publish_p50_us".into(),
        percentile(&mut publish_us, 0.5).into(),
    );
    figures.insert(
        "weights_one_way_p50_us".into(),
        w[1].parse::<f64>().unwrap_or(f64::NAN).into(),
    );
    figures.insert("cpu".into(), prc_common::machine::cpu_model().into());
    println!("{}", serde_json::Value::Object(figures));
}
