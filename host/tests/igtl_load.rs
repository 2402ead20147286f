//! Load benchmark of `navi igtl serve --emulated` (issue 13): 10 clients,
//! the stream at 100 Hz, each client also sending GET_STATUS at 100 Hz, for
//! 60 s. Checks that every client got every streamed tick (no dropped
//! telemetry, no dropped client), that the bridge's memory is flat, and
//! reports latency. Ignored by default (it takes a minute of real time):
//!
//! ```sh
//! cargo test -p navi --release --test igtl_load -- --ignored --nocapture
//! NAVI_IGTL_LOAD_S=10 cargo test -p navi --test igtl_load -- --ignored --nocapture
//! ```

use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use navi::igtl::{Content, Header, Message, QueryKind, StringMsg, HEADER_SIZE};

const NAVI: &str = env!("CARGO_BIN_EXE_navi");
const CLIENTS: usize = 10;
const RATE_HZ: f64 = 100.0;

fn now_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_secs_f64()
}

fn secs(ts: u64) -> f64 {
    (ts >> 32) as f64 + (ts & 0xffff_ffff) as f64 / 4_294_967_296.0
}

fn recv(s: &mut TcpStream) -> Option<Message> {
    let mut h = [0u8; HEADER_SIZE];
    s.read_exact(&mut h).ok()?;
    let header = Header::decode(&h).expect("valid header");
    let mut body = vec![0u8; header.body_len()];
    s.read_exact(&mut body).ok()?;
    Some(Message::decode_body(&header, &body).expect("valid body"))
}

fn rss_kib(pid: u32) -> u64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("VmRSS:"))
                .and_then(|v| v.split_whitespace().next()?.parse().ok())
        })
        .unwrap_or(0)
}

#[derive(Default)]
struct Seen {
    /// Timestamps of NeedleToRobot, in arrival order.
    stamps: Vec<u64>,
    /// Receive time minus the bridge's send timestamp, us.
    stream_latency_us: Vec<f64>,
    /// GET_STATUS to its STATUS, us.
    rtt_us: Vec<f64>,
}

fn pct(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

fn stats(s: &mut TcpStream) -> String {
    s.write_all(
        &Message::v1("Command", 0, Content::String(StringMsg::new("STATS")))
            .encode()
            .unwrap(),
    )
    .unwrap();
    loop {
        let m = recv(s).expect("stats reply");
        if let ("Reply", Content::String(t)) = (m.device_name.as_str(), &m.content) {
            if t.text().starts_with("stats ") {
                return t.text();
            }
        }
    }
}

#[test]
#[ignore = "a minute of real time; run with --ignored (see the module doc)"]
fn ten_clients_at_100_hz() {
    let duration = Duration::from_secs_f64(
        std::env::var("NAVI_IGTL_LOAD_S")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(60.0),
    );
    let mut child = Command::new(NAVI)
        .args(["igtl", "serve", "--emulated", "--listen", "127.0.0.1:0"])
        .args(["--rate-hz", "100"])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut out = BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    let addr = loop {
        line.clear();
        assert!(out.read_line(&mut line).unwrap() > 0);
        if let Some(a) = line.strip_prefix("listen ") {
            break a.trim().to_string();
        }
    };
    let stop = Arc::new(AtomicBool::new(false));
    let mut threads = Vec::new();
    for _ in 0..CLIENTS {
        let mut s = TcpStream::connect(&addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        let _ = s.set_nodelay(true);
        let mut w = s.try_clone().unwrap();
        let sent: Arc<Mutex<VecDeque<Instant>>> = Arc::default();
        let (sent_r, stop_r, stop_w) = (sent.clone(), stop.clone(), stop.clone());
        // The first message is the Arm STATUS of the connection.
        assert!(matches!(recv(&mut s).unwrap().content, Content::Status(_)));
        let reader = std::thread::spawn(move || {
            let mut seen = Seen::default();
            while !stop_r.load(Ordering::Relaxed) {
                let Some(m) = recv(&mut s) else { break };
                let at = Instant::now();
                match (m.device_name.as_str(), &m.content) {
                    ("NeedleToRobot", Content::Transform(_)) => {
                        seen.stamps.push(m.timestamp);
                        seen.stream_latency_us
                            .push((now_s() - secs(m.timestamp)) * 1e6);
                    }
                    ("Arm", Content::Status(_)) => {
                        if let Some(t) = sent_r.lock().unwrap().pop_front() {
                            seen.rtt_us.push((at - t).as_secs_f64() * 1e6);
                        }
                    }
                    _ => {}
                }
            }
            seen
        });
        let writer = std::thread::spawn(move || {
            let get = Message::v1(
                "Arm",
                0,
                Content::Query {
                    kind: QueryKind::Get,
                    data_type: "STATUS".into(),
                    body: Vec::new(),
                },
            )
            .encode()
            .unwrap();
            let period = Duration::from_secs_f64(1.0 / RATE_HZ);
            let mut next = Instant::now();
            while !stop_w.load(Ordering::Relaxed) {
                sent.lock().unwrap().push_back(Instant::now());
                if w.write_all(&get).is_err() {
                    break;
                }
                next += period;
                if let Some(d) = next.checked_duration_since(Instant::now()) {
                    std::thread::sleep(d);
                }
            }
        });
        threads.push((reader, writer));
    }
    let pid = child.id();
    std::thread::sleep(Duration::from_secs(5).min(duration / 4));
    let rss_start = rss_kib(pid);
    let t0 = Instant::now();
    let mut rss_max = rss_start;
    while t0.elapsed() < duration {
        std::thread::sleep(Duration::from_secs(1));
        rss_max = rss_max.max(rss_kib(pid));
    }
    let rss_end = rss_kib(pid);
    stop.store(true, Ordering::Relaxed);
    let mut all: Vec<Seen> = Vec::new();
    for (r, w) in threads {
        w.join().unwrap();
        all.push(r.join().unwrap());
    }
    let mut probe = TcpStream::connect(&addr).unwrap();
    probe
        .set_read_timeout(Some(Duration::from_secs(5)))
        .unwrap();
    let st = stats(&mut probe);
    let _ = child.kill();
    let _ = child.wait();

    // Every client got every tick of the common window, in order.
    let first = all.iter().map(|s| s.stamps[0]).max().unwrap();
    let last = all.iter().map(|s| *s.stamps.last().unwrap()).min().unwrap();
    let window = |s: &Seen| -> Vec<u64> {
        s.stamps
            .iter()
            .copied()
            .filter(|t| (first..=last).contains(t))
            .collect()
    };
    let reference = window(&all[0]);
    for (i, s) in all.iter().enumerate() {
        assert_eq!(window(s), reference, "client {i} missed or reordered ticks");
    }
    let span_s = secs(last) - secs(first);
    let rate = (reference.len() - 1) as f64 / span_s;
    let max_gap_ms = reference
        .windows(2)
        .map(|w| (secs(w[1]) - secs(w[0])) * 1e3)
        .fold(0.0, f64::max);
    let mut lat: Vec<f64> = all
        .iter()
        .flat_map(|s| s.stream_latency_us.clone())
        .collect();
    let mut rtt: Vec<f64> = all.iter().flat_map(|s| s.rtt_us.clone()).collect();
    let requests: usize = all.iter().map(|s| s.rtt_us.len()).sum();
    println!(
        "igtl load: {CLIENTS} clients, stream {RATE_HZ} Hz + GET_STATUS {RATE_HZ} Hz each, {:.0} s",
        duration.as_secs_f64()
    );
    println!(
        "  ticks in common window {} over {span_s:.1} s = {rate:.2} Hz, max gap {max_gap_ms:.1} ms",
        reference.len()
    );
    println!(
        "  stream latency (bridge stamp -> client) p50 {:.0} us, p99 {:.0} us, max {:.0} us ({} samples)",
        pct(&mut lat, 0.5),
        pct(&mut lat, 0.99),
        pct(&mut lat, 1.0),
        lat.len()
    );
    println!(
        "  GET_STATUS round trip p50 {:.0} us, p99 {:.0} us, max {:.0} us ({requests} answered)",
        pct(&mut rtt, 0.5),
        pct(&mut rtt, 0.99),
        pct(&mut rtt, 1.0)
    );
    println!(
        "  bridge RSS: {rss_start} KiB after warm-up, {rss_end} KiB at the end, max {rss_max} KiB"
    );
    println!("  {st}");
    assert!(st.contains("dropped_clients=0"), "{st}");
    assert!(st.contains("bad_input=0"), "{st}");
    assert!(rate > 0.97 * RATE_HZ, "stream at {rate:.2} Hz");
    assert!(
        rss_end <= rss_start + 4096,
        "memory grew {rss_start} -> {rss_end} KiB"
    );
    let expected = CLIENTS as f64 * RATE_HZ * duration.as_secs_f64();
    assert!(
        requests as f64 > 0.9 * expected,
        "{requests} of ~{expected} GET_STATUS answered"
    );
}
