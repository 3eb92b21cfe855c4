//! DATASET as an `http://` or `https://` URL of a zip archive (CALVIN's release zips, or any
//! zip of a CALVIN root), read with HTTP range requests: only the bytes a command needs.
//! docs/http.md is the user's side of this.
//!
//! A [`Remote`] is a [`ReadAt`]: the zip readers read it as they read a file. Underneath:
//!
//! - a probe for the last 16 KiB (a suffix range) gives the size, the ETag / Last-Modified and
//!   the end records; the central directory and the side files follow as the readers ask;
//! - every byte fetched lands in the [`cache`] (sparse file + journal) before it is read, so a
//!   second read of a member (an MCAP's state pass, then its image pass) costs nothing, and a
//!   killed run, rerun, fetches only what it had not;
//! - `--connections N` worker threads, each on its own connection from the client's pool, take
//!   ranges off one queue: what a reader waits for goes first, then what the readers announced
//!   ([`ReadAt::will_need`]: the next chunks of frames); ranges that lie close together were
//!   merged when announced, and are cut into pieces of at most [`MAX_PIECE`] so that all
//!   connections work. Read-ahead is what was announced (two chunks of frames at most), on disk;
//!   memory holds one 64 KiB buffer per connection;
//! - every request after the probe carries `If-Range` (the ETag, else Last-Modified), and every
//!   answer's `Content-Range` must be exactly the range asked of a file of the probed size: a
//!   file changed on the server is refused, never mixed. 5xx, 429, resets, timeouts and short
//!   bodies are retried with backoff ([`RETRIES`] times without progress), then the run fails
//!   naming the URL; 404, 403 and the like fail at once. Redirects are followed (at most 10).
//!
//! Proxies: `http_proxy` / `https_proxy` / `all_proxy` and `no_proxy`, as the client reads them.

pub mod cache;
pub mod range;

use std::collections::VecDeque;
use std::io::Read;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

use crate::error::{Error, Result};
use crate::source::zipfmt::ReadAt;
use crate::source::ReadOptions;

/// A piece of a range taken by one request at most: a kill loses at most this per connection,
/// and a few MB of frames keep all connections busy.
pub const MAX_PIECE: u64 = 4 << 20;
const MIN_PIECE: u64 = 64 << 10;
/// Announced ranges this close together are fetched as one (the gap is fetched and kept).
pub const COALESCE_GAP: u64 = 64 << 10;
/// Attempts of a range without progress before the run fails.
pub const RETRIES: u32 = 6;
/// The first request, a suffix range of the end record's fixed size: it gives the size and the
/// validators (which name the cache), and costs a rerun almost nothing; the end records and the
/// central directory are then read through the cache.
const PROBE: u64 = 22;
/// Ranges smaller than this are asked several to a request (at most [`MAX_PARTS`]).
const SMALL_PART: u64 = 64 << 10;
pub const MAX_PARTS: usize = 64;
/// A server that does not answer multi-range requests (it is then asked one range at a time).
const NO_MULTI: &str = "the server does not answer multi-range requests";
/// `--state-prefix`: bytes of each frame member's data fetched and inflated.
pub const STATE_PREFIX: u64 = 1536;

/// A DATASET that is a URL (`http://` or `https://`, any case).
pub fn is_url(p: &Path) -> bool {
    p.to_str().is_some_and(|s| {
        let l = s.get(..8).unwrap_or(s).to_ascii_lowercase();
        l.starts_with("http://") || l.starts_with("https://")
    })
}

/// Counters of what was fetched (shown by the progress bar, told by tests through the server).
#[derive(Debug, Default)]
pub struct Stats {
    pub bytes: AtomicU64,
    pub requests: AtomicU64,
    pub in_flight: AtomicU64,
    pub max_in_flight: AtomicU64,
}

struct Shared {
    /// Ranges to fetch, in order; what a reader waits for is pushed to the front.
    queue: VecDeque<(u64, u64)>,
    /// Ranges being fetched.
    pending: Vec<(u64, u64)>,
    /// The first error that ends the run.
    failed: Option<String>,
}

pub struct Remote {
    pub url: String,
    pub len: u64,
    /// For `If-Range`: a strong ETag, else Last-Modified.
    validator: Option<String>,
    agent: ureq::Agent,
    cache: cache::Cache,
    shared: Mutex<Shared>,
    cv: Condvar,
    pub stats: Stats,
    connections: usize,
    /// Multi-range requests answered (until a server shows it does not).
    multi: std::sync::atomic::AtomicBool,
    bar: indicatif::ProgressBar,
}

/// How a request failed: worth another try, or not.
enum Fail {
    Retry(String),
    Fatal(String),
}

fn agent(connections: usize) -> ureq::Agent {
    // ring: no post-quantum key exchange (hence rustls's deprecation note), but a plain cc
    // build; aws-lc-rs, ureq's default, needs cmake and minutes of C.
    #[allow(deprecated)]
    let crypto = Arc::new(rustls::crypto::ring::default_provider());
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .max_redirects(10)
        .max_idle_connections_per_host(connections.max(1))
        .max_idle_connections(connections.max(1) * 2)
        .timeout_connect(Some(Duration::from_secs(15)))
        .timeout_recv_response(Some(Duration::from_secs(30)))
        // A body that stalls this long is a failed attempt (retried), not a hang.
        .timeout_per_read(Some(Duration::from_secs(30)))
        .user_agent(concat!("calvin-tool/", env!("CARGO_PKG_VERSION")))
        .tls_config(
            ureq::tls::TlsConfig::builder()
                .provider(ureq::tls::TlsProvider::Rustls)
                .unversioned_rustls_crypto_provider(crypto)
                .build(),
        )
        .build()
        .new_agent()
}

fn status_text(code: u16) -> &'static str {
    match code {
        400 => "Bad Request",
        401 => "Unauthorized",
        403 => "Forbidden",
        404 => "Not Found",
        410 => "Gone",
        416 => "Range Not Satisfiable",
        429 => "Too Many Requests",
        500 => "Internal Server Error",
        502 => "Bad Gateway",
        503 => "Service Unavailable",
        504 => "Gateway Timeout",
        _ => "",
    }
}

fn header(r: &ureq::http::Response<ureq::Body>, name: &str) -> Option<String> {
    r.headers()
        .get(name)
        .and_then(|v| v.to_str().ok())
        .map(|s| s.trim().to_string())
}

/// A transport error: retried unless it cannot get better by waiting.
fn transport(e: ureq::Error) -> Fail {
    match e {
        ureq::Error::Timeout(_) | ureq::Error::Io(_) | ureq::Error::ConnectionFailed => {
            Fail::Retry(e.to_string())
        }
        ureq::Error::Protocol(_) => Fail::Retry(e.to_string()),
        ureq::Error::TooManyRedirects => Fail::Fatal("more than 10 redirects".into()),
        e => Fail::Fatal(e.to_string()),
    }
}

/// Keep trying `f` while it fails with [`Fail::Retry`] (and `progress` says nothing arrived),
/// waiting 0.25 s, 0.5 s, ... 4 s between attempts.
fn with_retries<T>(
    mut f: impl FnMut() -> std::result::Result<T, Fail>,
) -> std::result::Result<T, String> {
    let mut attempt = 0;
    loop {
        crate::cancel::check().map_err(|e| e.detail)?;
        match f() {
            Ok(v) => return Ok(v),
            Err(Fail::Fatal(m)) => return Err(m),
            Err(Fail::Retry(m)) => {
                attempt += 1;
                if attempt >= RETRIES {
                    return Err(format!("{m} ({attempt} attempts)"));
                }
                std::thread::sleep(Duration::from_millis(250u64 << (attempt - 1).min(4)));
            }
        }
    }
}

/// Archives opened in this process by URL (`report` opens its DATASET twice): a registry of
/// open connections and caches, not a setting (those come with [`open`]'s options).
static OPENED: Mutex<Vec<Arc<Remote>>> = Mutex::new(Vec::new());

/// Open `url`: probe it, open its cache, start the connections (`opts`: how many, the cache
/// folder, whether the bar shows).
pub fn open(url: &str, opts: &ReadOptions) -> Result<Arc<Remote>> {
    if let Some(r) = OPENED
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .iter()
        .find(|r| r.url == url)
    {
        return Ok(r.clone());
    }
    let connections = opts.connections.clamp(1, 64);
    let agent = agent(connections);
    let err = |d: String| Error::new(url, d);
    // The probe: the last bytes, the size and the validators.
    let (tail, len, etag, modified) = with_retries(|| {
        let r = agent
            .get(url)
            .header("Range", format!("bytes=-{PROBE}"))
            .call()
            .map_err(transport)?;
        let code = r.status().as_u16();
        match code {
            206 => {}
            200 => {
                return Err(Fail::Fatal(
                    "the server ignores Range requests (it answered the whole file to a range): calvin-tool reads an archive over HTTP by ranges; download it first (curl -O URL), or stream it for state-only outputs (curl -s URL | calvin-tool ... -)".into(),
                ))
            }
            416 => return Err(Fail::Fatal("HTTP 416 Range Not Satisfiable: an empty file?".into())),
            500..=599 | 429 | 408 => {
                return Err(Fail::Retry(format!("HTTP {code} {}", status_text(code))))
            }
            _ => return Err(Fail::Fatal(format!("HTTP {code} {}", status_text(code)))),
        }
        let cr = header(&r, "content-range")
            .ok_or_else(|| Fail::Fatal("a 206 answer without Content-Range".into()))?;
        let cr = range::parse_content_range(&cr).map_err(Fail::Fatal)?;
        let (Some((a, b)), Some(len)) = (cr.range, cr.total) else {
            return Err(Fail::Fatal(
                "the server does not tell the file's size (Content-Range without a length)".into(),
            ));
        };
        if b + 1 != len || b - a + 1 > PROBE {
            return Err(Fail::Fatal(format!(
                "asked for the last {PROBE} bytes, the server answered bytes {a}-{b} of {len}"
            )));
        }
        let (etag, modified) = (header(&r, "etag"), header(&r, "last-modified"));
        let want = (b - a + 1) as usize;
        let mut body = vec![0u8; want];
        let mut reader = r.into_body().into_reader();
        read_full(&mut reader, &mut body).map_err(Fail::Retry)?;
        Ok((body, len, etag, modified))
    })
    .map_err(err)?;
    let validator = etag
        .clone()
        .filter(|e| !e.starts_with("W/"))
        .or(modified.clone());
    let key = {
        use std::hash::Hasher;
        let mut h = twox_hash::XxHash3_64::new();
        for part in [
            url,
            etag.as_deref().unwrap_or(""),
            modified.as_deref().unwrap_or(""),
        ] {
            h.write(part.as_bytes());
            h.write(&[0]);
        }
        h.write(&len.to_le_bytes());
        format!("{:016x}", h.finish())
    };
    let root = opts
        .cache
        .clone()
        .or_else(cache::default_dir)
        .ok_or_else(|| {
            err("no cache folder: HOME and XDG_CACHE_HOME are unset; give --cache DIR".into())
        })?;
    let about = format!(
        "url: {url}\nsize: {len}\netag: {}\nlast-modified: {}\n",
        etag.as_deref().unwrap_or("-"),
        modified.as_deref().unwrap_or("-")
    );
    let cache = cache::Cache::open(&root, &key, len, &about)?;
    cache
        .write(len - tail.len() as u64, &tail)
        .map_err(|e| Error::new(&cache.dir, format!("cannot write the cache: {e}")))?;
    let host = url.split('/').nth(2).unwrap_or(url).to_string();
    let bar = crate::progress::bytes_bar(&format!("fetching from {host}"), opts.quiet);
    let r = Arc::new(Remote {
        url: url.to_string(),
        len,
        validator,
        agent,
        cache,
        shared: Mutex::new(Shared {
            queue: VecDeque::new(),
            pending: Vec::new(),
            failed: None,
        }),
        cv: Condvar::new(),
        stats: Stats::default(),
        connections,
        multi: std::sync::atomic::AtomicBool::new(true),
        bar,
    });
    r.stats
        .bytes
        .fetch_add(tail.len() as u64, Ordering::Relaxed);
    r.stats.requests.fetch_add(1, Ordering::Relaxed);
    for i in 0..connections {
        let w = r.clone();
        std::thread::Builder::new()
            .name(format!("http-{i}"))
            .spawn(move || w.work())
            .map_err(|e| err(format!("cannot start a connection thread: {e}")))?;
    }
    OPENED
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .push(r.clone());
    Ok(r)
}

/// Fill `buf` from `r`; a body that ends first is a short body.
fn read_full(r: &mut impl std::io::Read, buf: &mut [u8]) -> std::result::Result<(), String> {
    let mut got = 0;
    while got < buf.len() {
        match r.read(&mut buf[got..]) {
            Ok(0) => return Err(format!("the body ended after {got} of {} bytes", buf.len())),
            Ok(n) => got += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(format!("reading the body: {e}")),
        }
    }
    Ok(())
}

/// Put `r` at the front of the queue. When an announced range holds its start, the rest of
/// that range comes forward with it: a reader waiting for one frame of a chunk has the
/// frames after it fetched in the same pieces, not one small request per frame.
fn bring_forward(queue: &mut VecDeque<(u64, u64)>, r: (u64, u64)) {
    let (a, b) = r;
    match queue.iter().position(|&(s, e)| s <= a && a < e) {
        Some(i) => {
            let (s, e) = queue[i];
            if s < a {
                queue[i] = (s, a);
            } else {
                queue.remove(i);
            }
            queue.push_front((a, e.max(b)));
        }
        None => queue.push_front(r),
    }
}

/// `[a, b)` without the parts of `taken` (sorted or not).
fn subtract(gaps: Vec<(u64, u64)>, taken: &[(u64, u64)]) -> Vec<(u64, u64)> {
    let mut out = gaps;
    for &(s, e) in taken {
        out = out
            .into_iter()
            .flat_map(|(a, b)| {
                if e <= a || b <= s {
                    vec![(a, b)]
                } else {
                    let mut v = Vec::new();
                    if a < s {
                        v.push((a, s));
                    }
                    if e < b {
                        v.push((e, b));
                    }
                    v
                }
            })
            .collect();
    }
    out
}

impl Remote {
    /// Bytes the cache holds of the archive.
    pub fn held(&self) -> u64 {
        self.cache.held()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Shared> {
        self.shared.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// A worker: take ranges off the queue, fetch them into the cache, tell the readers.
    fn work(&self) {
        loop {
            let job = {
                let mut sh = self.lock();
                loop {
                    if sh.failed.is_none() {
                        if let Some(j) = self.take(&mut sh) {
                            sh.pending.extend_from_slice(&j);
                            break j;
                        }
                    }
                    sh = self.cv.wait(sh).unwrap_or_else(|e| e.into_inner());
                }
            };
            let r = self.fetch_all(&job);
            let mut sh = self.lock();
            for r in &job {
                if let Some(i) = sh.pending.iter().position(|p| p == r) {
                    sh.pending.swap_remove(i);
                }
            }
            if let Err(e) = r {
                sh.failed.get_or_insert(e);
            }
            drop(sh);
            self.cv.notify_all();
        }
    }

    /// The next ranges to fetch: the first part of the queue's front not held nor being
    /// fetched, at most a fair share of what is queued (so every connection gets some) within
    /// [`MIN_PIECE`]..[`MAX_PIECE`]. A small one (a frame's state prefix) comes with the small
    /// ones queued after it, asked in one multi-range request where the server answers those.
    fn take(&self, sh: &mut Shared) -> Option<Vec<(u64, u64)>> {
        let queued: u64 = sh.queue.iter().map(|(a, b)| b - a).sum();
        let piece = (queued / self.connections as u64).clamp(MIN_PIECE, MAX_PIECE);
        let multi = self.multi.load(Ordering::Relaxed);
        let most = (sh.queue.len() / self.connections).clamp(1, MAX_PARTS);
        let mut job: Vec<(u64, u64)> = Vec::new();
        let mut total = 0u64;
        while let Some((a, b)) = sh.queue.pop_front() {
            let pending: Vec<(u64, u64)> = sh.pending.iter().chain(&job).copied().collect();
            let gaps = subtract(self.cache.missing(a, b), &pending);
            let Some(&(s, e)) = gaps.first() else {
                continue;
            };
            let small = e - s < SMALL_PART;
            let batch = small && multi;
            if !job.is_empty() && !batch {
                sh.queue.push_front((a, b));
                break;
            }
            let end = e.min(s + piece);
            let mut rest: Vec<(u64, u64)> = Vec::new();
            if end < e {
                rest.push((end, e));
            }
            rest.extend_from_slice(&gaps[1..]);
            for r in rest.into_iter().rev() {
                sh.queue.push_front(r);
            }
            job.push((s, end));
            total += end - s;
            if !(small && multi) || job.len() >= most || total >= MAX_PIECE {
                break;
            }
        }
        (!job.is_empty()).then_some(job)
    }

    /// Fetch every range of `job`: several in one request when there are several (what the
    /// server did not send then, one by one).
    fn fetch_all(&self, job: &[(u64, u64)]) -> std::result::Result<(), String> {
        if job.len() > 1 && self.multi.load(Ordering::Relaxed) {
            let r = with_retries(|| self.counted(|| self.request_many(job)));
            match r {
                Ok(()) => {}
                Err(m) if m == NO_MULTI => self.multi.store(false, Ordering::Relaxed),
                Err(m) => return Err(m),
            }
        }
        for &(a, b) in job {
            if !self.cache.missing(a, b).is_empty() {
                self.fetch(a, b)?;
            }
        }
        Ok(())
    }

    /// Fetch `[a, b)` into the cache: retried from where a failed attempt stopped.
    fn fetch(&self, a: u64, b: u64) -> std::result::Result<(), String> {
        let mut at = a;
        let mut attempt = 0u32;
        while at < b {
            crate::cancel::check().map_err(|e| e.detail)?;
            match self.counted(|| self.request_inner(at, b)) {
                Ok(()) => return Ok(()),
                Err(Fail::Fatal(m)) => return Err(m),
                Err(Fail::Retry(m)) => {
                    let now = self.cache.missing(at, b).first().map_or(b, |&(s, _)| s);
                    if now > at {
                        // Progress: a cut body resumes where it stopped.
                        attempt = 0;
                        at = now;
                        continue;
                    }
                    attempt += 1;
                    if attempt >= RETRIES {
                        return Err(format!("bytes {at}-{}: {m} ({attempt} attempts)", b - 1));
                    }
                    std::thread::sleep(Duration::from_millis(250u64 << (attempt - 1).min(4)));
                }
            }
        }
        Ok(())
    }

    /// One request, counted (requests, in flight).
    fn counted<T>(&self, f: impl FnOnce() -> T) -> T {
        let s = &self.stats;
        s.requests.fetch_add(1, Ordering::Relaxed);
        let now = s.in_flight.fetch_add(1, Ordering::Relaxed) + 1;
        s.max_in_flight.fetch_max(now, Ordering::Relaxed);
        let r = f();
        s.in_flight.fetch_sub(1, Ordering::Relaxed);
        r
    }

    /// The answer's status, as a failure unless 206.
    fn check_status(&self, code: u16, what: &str) -> std::result::Result<(), Fail> {
        match code {
            206 => Ok(()),
            200 => Err(Fail::Fatal(
                "the file changed on the server during the run (it answered the whole file to a range request bound to the version first read, If-Range): nothing was written; run again to read the new version".into(),
            )),
            416 => Err(Fail::Fatal(format!(
                "the file changed on the server during the run (HTTP 416: {what} are no longer there): nothing was written"
            ))),
            500..=599 | 429 | 408 => Err(Fail::Retry(format!("HTTP {code} {}", status_text(code)))),
            _ => Err(Fail::Fatal(format!("HTTP {code} {}", status_text(code)))),
        }
    }

    /// A Content-Range of this file (its size as probed) holding `[first, last]`.
    fn check_range(&self, cr: &str) -> std::result::Result<(u64, u64), Fail> {
        let cr = range::parse_content_range(cr).map_err(Fail::Fatal)?;
        if cr.total.is_some_and(|t| t != self.len) {
            return Err(Fail::Fatal(format!(
                "the file changed on the server during the run (it is now {} bytes, was {}): nothing was written",
                cr.total.unwrap_or(0),
                self.len
            )));
        }
        cr.range
            .ok_or_else(|| Fail::Fatal("a 206 answer without a range".into()))
    }

    /// Several ranges in one request (`Range: bytes=a-b,c-d,...`). The answer is read whole
    /// into memory, refused past the bytes asked plus a part header each, and parsed by
    /// [`range::parse_byteranges`]. A server answering the whole file (200) does not do
    /// multi-range requests (or the file changed: the single requests that follow tell): its
    /// body is not read. [`NO_MULTI`] says so.
    fn request_many(&self, job: &[(u64, u64)]) -> std::result::Result<(), Fail> {
        let spec: Vec<String> = job.iter().map(|(a, b)| format!("{a}-{}", b - 1)).collect();
        let mut req = self
            .agent
            .get(&self.url)
            .header("Range", format!("bytes={}", spec.join(",")));
        if let Some(v) = &self.validator {
            req = req.header("If-Range", v);
        }
        let r = req.call().map_err(transport)?;
        let code = r.status().as_u16();
        if code == 200 {
            return Err(Fail::Fatal(NO_MULTI.into()));
        }
        self.check_status(code, "the ranges asked")?;
        let asked: u64 = job.iter().map(|(a, b)| b - a).sum();
        let ctype = header(&r, "content-type").unwrap_or_default();
        let Some(boundary) = range::byteranges_boundary(&ctype).map(str::to_string) else {
            // One range for all (a server may merge them): stored as a single answer is.
            let cr = header(&r, "content-range")
                .ok_or_else(|| Fail::Fatal("a 206 answer without Content-Range".into()))?;
            let (first, last) = self.check_range(&cr)?;
            if last - first + 1 > asked + MAX_PARTS as u64 * COALESCE_GAP {
                return Err(Fail::Fatal(NO_MULTI.into()));
            }
            self.store_body(r.into_body().into_reader(), first, last + 1)?;
            if job.iter().any(|&(a, b)| a < first || b > last + 1) {
                // Only some of the ranges (the first, as some object stores answer).
                self.multi.store(false, Ordering::Relaxed);
            }
            return Ok(());
        };
        let limit = asked + job.len() as u64 * (256 + boundary.len() as u64) + 1024;
        let mut body = Vec::new();
        r.into_body()
            .into_reader()
            .take(limit + 1)
            .read_to_end(&mut body)
            .map_err(|e| Fail::Retry(format!("reading the body: {e}")))?;
        if body.len() as u64 > limit {
            return Err(Fail::Fatal(NO_MULTI.into()));
        }
        // A body that does not parse (cut short, or a server's own idea of the format): the
        // ranges are asked one by one instead.
        let parts =
            range::parse_byteranges(&body, &boundary).map_err(|_| Fail::Fatal(NO_MULTI.into()))?;
        for p in parts {
            if p.last >= self.len {
                return Err(Fail::Fatal(format!(
                    "a part of bytes {}-{} of a {}-byte file",
                    p.first, p.last, self.len
                )));
            }
            let data = &body[p.data];
            self.cache.write(p.first, data).map_err(|e| {
                Fail::Fatal(format!(
                    "cannot write the cache ({}): {e}",
                    self.cache.dir.display()
                ))
            })?;
            self.stats
                .bytes
                .fetch_add(data.len() as u64, Ordering::Relaxed);
            self.bar.inc(data.len() as u64);
        }
        drop(self.lock());
        self.cv.notify_all();
        Ok(())
    }

    /// A single range's body, `[a, b)` of the file, written to the cache as it arrives: at
    /// most those bytes are read, whatever the headers say.
    fn store_body(
        &self,
        mut reader: impl std::io::Read,
        a: u64,
        b: u64,
    ) -> std::result::Result<(), Fail> {
        let mut buf = vec![0u8; (b - a).min(64 << 10) as usize];
        let mut at = a;
        while at < b {
            let n = (b - at).min(buf.len() as u64) as usize;
            let got = match reader.read(&mut buf[..n]) {
                Ok(0) => {
                    return Err(Fail::Retry(format!(
                        "the body ended after {} of {} bytes",
                        at - a,
                        b - a
                    )))
                }
                Ok(g) => g,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(e) => return Err(Fail::Retry(format!("reading the body: {e}"))),
            };
            self.cache.write(at, &buf[..got]).map_err(|e| {
                Fail::Fatal(format!(
                    "cannot write the cache ({}): {e}",
                    self.cache.dir.display()
                ))
            })?;
            at += got as u64;
            self.stats.bytes.fetch_add(got as u64, Ordering::Relaxed);
            self.bar.inc(got as u64);
            // A reader waiting for the start of this range need not wait for its end.
            drop(self.lock());
            self.cv.notify_all();
        }
        Ok(())
    }

    /// One GET of `[a, b)`.
    fn request_inner(&self, a: u64, b: u64) -> std::result::Result<(), Fail> {
        let mut req = self
            .agent
            .get(&self.url)
            .header("Range", format!("bytes={a}-{}", b - 1));
        if let Some(v) = &self.validator {
            req = req.header("If-Range", v);
        }
        let r = req.call().map_err(transport)?;
        self.check_status(r.status().as_u16(), &format!("bytes {a}-{}", b - 1))?;
        let cr = header(&r, "content-range")
            .ok_or_else(|| Fail::Fatal("a 206 answer without Content-Range".into()))?;
        let got = self.check_range(&cr)?;
        if got != (a, b - 1) {
            return Err(Fail::Fatal(format!(
                "asked for bytes {a}-{}, the server answered bytes {}-{}",
                b - 1,
                got.0,
                got.1
            )));
        }
        self.store_body(r.into_body().into_reader(), a, b)
    }
}

impl ReadAt for Remote {
    fn read_exact_at(&self, buf: &mut [u8], at: u64) -> std::io::Result<()> {
        let end = at
            .checked_add(buf.len() as u64)
            .filter(|&e| e <= self.len)
            .ok_or_else(|| std::io::Error::other("read past the end of the archive"))?;
        let mut asked = false;
        let mut sh = self.lock();
        loop {
            if let Some(e) = &sh.failed {
                return Err(std::io::Error::other(format!("{}: {e}", self.url)));
            }
            let gaps = self.cache.missing(at, end);
            if gaps.is_empty() {
                break;
            }
            if !asked {
                // What a reader waits for goes first.
                for g in gaps.into_iter().rev() {
                    bring_forward(&mut sh.queue, g);
                }
                asked = true;
                self.cv.notify_all();
            }
            let (g, _) = self
                .cv
                .wait_timeout(sh, Duration::from_millis(500))
                .unwrap_or_else(|e| e.into_inner());
            sh = g;
            if crate::cancel::check().is_err() {
                return Err(std::io::Error::other("stopped"));
            }
        }
        drop(sh);
        self.cache.read(buf, at)
    }

    fn will_need(&self, ranges: &[(u64, u64)], now: bool) {
        // By offset: a chunk is read whole whatever the order, and an archive made by `zip -r`
        // holds an episode's frames in directory order, scattered; sorted, those that lie close
        // together are fetched by one request. (A reader waiting for one brings its piece
        // forward.)
        let mut sorted = ranges.to_vec();
        sorted.sort_unstable();
        let mut merged: Vec<(u64, u64)> = Vec::new();
        for &(a, b) in &sorted {
            let b = b.min(self.len);
            if a >= b {
                continue;
            }
            match merged.last_mut() {
                Some(l) if a >= l.0 && a <= l.1 + COALESCE_GAP => l.1 = l.1.max(b),
                _ => merged.push((a, b)),
            }
        }
        merged.retain(|r| !self.cache.missing(r.0, r.1).is_empty());
        let mut sh = self.lock();
        if now {
            for r in merged.into_iter().rev() {
                bring_forward(&mut sh.queue, r);
            }
        } else {
            sh.queue.extend(merged);
        }
        drop(sh);
        self.cv.notify_all();
    }
}

impl Drop for Remote {
    fn drop(&mut self) {
        self.bar.finish_and_clear();
    }
}

/// Each URL opened in this process, with what it cost (for `info`).
pub fn opened() -> Vec<Arc<Remote>> {
    OPENED.lock().unwrap_or_else(|e| e.into_inner()).clone()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_are_told_from_paths() {
        assert!(is_url(Path::new("http://h/a.zip")));
        assert!(is_url(Path::new("HTTPS://h/a.zip")));
        assert!(!is_url(Path::new("http:/h")));
        assert!(!is_url(Path::new("fixtures/http/x.zip")));
    }

    #[test]
    fn subtract_leaves_the_parts_not_taken() {
        assert_eq!(
            subtract(vec![(0, 100)], &[(10, 20), (50, 60)]),
            [(0, 10), (20, 50), (60, 100)]
        );
        assert_eq!(subtract(vec![(0, 100)], &[(0, 100)]), []);
    }
}
