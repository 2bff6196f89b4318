//! The socket ends (Unix domain stream socket, TCP loopback): blocking or busy-polled reads,
//! length-prefixed frames carrying the bytes of the same `#[repr(C)]` structs, no serialization
//! beyond the copy.
//!
//! Frame: a little-endian `u32` byte count, then the header's bytes, then the slice's bytes.

use super::{
    ClientEnd, Incoming, ReplyCheck, RunSamples, RunSpec, ServerEnd, SocketWait, StepCheck,
    StepMotion, Timing, Work, fill_header, run_pair, scene, touch,
};
use anyhow::{Context, Result, anyhow, ensure};
use hilo_wire::types::{AgentControl, AgentState, MAX_SIGNAL_SLOTS, StepHeader, StepReplyHeader};
use std::io::{self, IoSlice, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Plain data: `#[repr(C)]`, no padding bytes, every bit pattern a valid value.
///
/// # Safety
/// Only for types meeting all three; the byte views below rely on it.
unsafe trait Plain: Copy {}

// SAFETY: all four are `#[repr(C)]` structs of integers, floats and arrays of them (every bit
// pattern valid) whose field sizes add up to their size (pinned by `hilo_wire`'s
// `layouts_are_pinned` test and the assertions below): no padding.
unsafe impl Plain for StepHeader {}
// SAFETY: as above.
unsafe impl Plain for AgentState {}
// SAFETY: as above.
unsafe impl Plain for StepReplyHeader {}
// SAFETY: as above.
unsafe impl Plain for AgentControl {}

const _: () = {
    // Sums of the field sizes: any padding would make the size larger.
    assert!(size_of::<StepHeader>() == 4 + 4 + 8 + 8 + 8 + 4 + 4 + 4 + 4 + MAX_SIGNAL_SLOTS);
    assert!(size_of::<AgentState>() == 8 + 4 + 4 + 9 * 4 + 4 + 6 * 4);
    assert!(size_of::<StepReplyHeader>() == 4 + 4 + 8 + 8 + 6 * 4 + 8 * 4 + 48 + 48 + 240);
    assert!(size_of::<AgentControl>() == 8 + 6 * 4);
};

fn bytes_of<T: Plain>(v: &[T]) -> &[u8] {
    // SAFETY: `T: Plain` has no padding, so all `size_of_val(v)` bytes are initialised; the
    // borrow keeps `v` alive and unchanged.
    unsafe { std::slice::from_raw_parts(v.as_ptr().cast::<u8>(), size_of_val(v)) }
}

fn bytes_of_mut<T: Plain>(v: &mut [T]) -> &mut [u8] {
    // SAFETY: as `bytes_of`; any bytes written form a valid `T` (every bit pattern is valid).
    unsafe { std::slice::from_raw_parts_mut(v.as_mut_ptr().cast::<u8>(), size_of_val(v)) }
}

/// `write_all` for several buffers, with one `writev` where the kernel takes it all.
fn write_all_vectored(w: &mut impl Write, mut bufs: &mut [IoSlice<'_>]) -> io::Result<()> {
    while !bufs.is_empty() {
        match w.write_vectored(bufs) {
            Ok(0) => return Err(io::ErrorKind::WriteZero.into()),
            Ok(n) => IoSlice::advance_slices(&mut bufs, n),
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

/// A connected stream whose reads and writes are retried at once when they would block: set
/// non-blocking, that is the socket's busy-poll; left blocking, they never would, and it is a
/// plain stream.
struct Retrying<S>(S);

/// Retries `op` while it would block or is interrupted.
fn spin_on<T>(mut op: impl FnMut() -> io::Result<T>) -> io::Result<T> {
    loop {
        match op() {
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock | io::ErrorKind::Interrupted
                ) =>
            {
                core::hint::spin_loop();
            }
            r => return r,
        }
    }
}

impl<S: Read> Read for Retrying<S> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        spin_on(|| self.0.read(buf))
    }
}

impl<S: Write> Write for Retrying<S> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        spin_on(|| self.0.write(buf))
    }

    fn write_vectored(&mut self, bufs: &[IoSlice<'_>]) -> io::Result<usize> {
        spin_on(|| self.0.write_vectored(bufs))
    }

    fn flush(&mut self) -> io::Result<()> {
        spin_on(|| self.0.flush())
    }
}

/// Reads a frame's length; `None` at a clean end of stream.
fn read_len(r: &mut impl Read) -> io::Result<Option<usize>> {
    let mut b = [0u8; 4];
    let mut got = 0;
    while got < b.len() {
        match r.read(&mut b[got..]) {
            Ok(0) if got == 0 => return Ok(None),
            Ok(0) => return Err(io::ErrorKind::UnexpectedEof.into()),
            Ok(n) => got += n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(Some(u32::from_le_bytes(b) as usize))
}

/// Splits a frame length into the count of slice elements after a header of `H` bytes.
fn elements<H, T>(len: usize) -> Result<usize> {
    ensure!(
        len >= size_of::<H>() && (len - size_of::<H>()).is_multiple_of(size_of::<T>()),
        "bad frame length {len}"
    );
    Ok((len - size_of::<H>()) / size_of::<T>())
}

fn frame_len(bytes: usize) -> Result<[u8; 4]> {
    Ok(u32::try_from(bytes)
        .map_err(|_| anyhow!("a frame of {bytes} bytes is too long"))?
        .to_le_bytes())
}

/// The server end of a stream: the request and reply buffers are its own, reused.
struct StreamServer<S> {
    stream: S,
    header: Box<StepHeader>,
    agents: Vec<AgentState>,
    n: usize,
    controls: Vec<AgentControl>,
}

impl<S> StreamServer<S> {
    fn new(stream: S, max_agents: usize) -> Self {
        Self {
            stream,
            header: Box::default(),
            agents: vec![AgentState::default(); max_agents],
            n: 0,
            controls: Vec::with_capacity(max_agents),
        }
    }
}

/// A request read into the server's buffers.
struct StreamRequest<'a, S> {
    end: &'a mut StreamServer<S>,
}

impl<S: Read + Write> Incoming for StreamRequest<'_, S> {
    fn header(&self) -> &StepHeader {
        &self.end.header
    }

    fn agents(&self) -> &[AgentState] {
        &self.end.agents[..self.end.n]
    }

    fn reply(
        self,
        header: &StepReplyHeader,
        control: impl FnMut(&AgentState) -> AgentControl,
    ) -> Result<Duration> {
        let end = self.end;
        let t0 = Instant::now();
        end.controls.clear();
        end.controls.extend(end.agents[..end.n].iter().map(control));
        let fill = t0.elapsed();
        let len = frame_len(size_of::<StepReplyHeader>() + size_of_val(&end.controls[..]))?;
        let mut bufs = [
            IoSlice::new(&len),
            IoSlice::new(bytes_of(std::slice::from_ref(header))),
            IoSlice::new(bytes_of(&end.controls)),
        ];
        write_all_vectored(&mut end.stream, &mut bufs).context("write reply")?;
        Ok(fill)
    }
}

impl<S: Read + Write> ServerEnd for StreamServer<S> {
    type Request<'a>
        = StreamRequest<'a, S>
    where
        S: 'a;

    fn receive(&mut self, _stop: &AtomicBool) -> Result<Option<StreamRequest<'_, S>>> {
        // Blocking: the client closing its end is the stop.
        let Some(len) = read_len(&mut self.stream).context("read request length")? else {
            return Ok(None);
        };
        let n = elements::<StepHeader, AgentState>(len)?;
        ensure!(
            n <= self.agents.len(),
            "a request of {n} agents exceeds the server's {}",
            self.agents.len()
        );
        self.stream
            .read_exact(bytes_of_mut(std::slice::from_mut(&mut *self.header)))
            .context("read request header")?;
        self.stream
            .read_exact(bytes_of_mut(&mut self.agents[..n]))
            .context("read request agents")?;
        self.n = n;
        Ok(Some(StreamRequest { end: self }))
    }
}

/// The client end of a stream.
struct StreamClient<S> {
    stream: S,
    work: Work,
    base: Vec<AgentState>,
    header: Box<StepHeader>,
    agents: Vec<AgentState>,
    reply: Box<StepReplyHeader>,
    controls: Vec<AgentControl>,
}

impl<S> StreamClient<S> {
    fn new(stream: S, max_agents: usize, work: Work) -> Self {
        Self {
            stream,
            work,
            base: scene(max_agents),
            header: Box::default(),
            agents: Vec::with_capacity(max_agents),
            reply: Box::default(),
            controls: vec![AgentControl::default(); max_agents],
        }
    }
}

impl<S: Read + Write> ClientEnd for StreamClient<S> {
    fn round_trip(
        &mut self,
        step: u64,
        agents: usize,
        check: &mut ReplyCheck<'_>,
    ) -> Result<Timing> {
        let mut t0 = Instant::now();
        fill_header(&mut self.header, step, agents);
        self.agents.clear();
        let m = StepMotion::at(step);
        self.agents
            .extend(self.base[..agents].iter().map(|b| m.apply(b)));
        if self.work == Work::Bare {
            t0 = Instant::now();
        }
        let len = frame_len(size_of::<StepHeader>() + size_of_val(&self.agents[..]))?;
        let mut bufs = [
            IoSlice::new(&len),
            IoSlice::new(bytes_of(std::slice::from_ref(&*self.header))),
            IoSlice::new(bytes_of(&self.agents)),
        ];
        write_all_vectored(&mut self.stream, &mut bufs).context("write request")?;
        let sent = t0.elapsed();
        let len = read_len(&mut self.stream)
            .context("read reply length")?
            .ok_or_else(|| anyhow!("the server closed the connection"))?;
        let m = elements::<StepReplyHeader, AgentControl>(len)?;
        self.stream
            .read_exact(bytes_of_mut(std::slice::from_mut(&mut *self.reply)))
            .context("read reply header")?;
        if self.controls.len() < m {
            self.controls.resize(m, AgentControl::default());
        }
        self.stream
            .read_exact(bytes_of_mut(&mut self.controls[..m]))
            .context("read reply controls")?;
        if self.work == Work::Exchange {
            std::hint::black_box(touch(&self.controls[..m]));
        }
        let rtt = t0.elapsed();
        check(&self.reply, &self.controls[..m])?;
        Ok(Timing { rtt, send: sent })
    }
}

/// How long the server thread waits for its one client to connect.
const ACCEPT_TIMEOUT: Duration = Duration::from_secs(10);

/// Accepts one connection with `accept` polled on a non-blocking listener, giving up on `stop`.
fn accept_one<S>(stop: &AtomicBool, mut accept: impl FnMut() -> io::Result<S>) -> Result<S> {
    let start = Instant::now();
    loop {
        match accept() {
            Ok(s) => return Ok(s),
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => {
                if stop.load(Ordering::Acquire) || start.elapsed() > ACCEPT_TIMEOUT {
                    return Err(anyhow!("no client connected"));
                }
                std::thread::sleep(Duration::from_micros(200));
            }
            Err(e) => return Err(e).context("accept"),
        }
    }
}

/// Runs `spec` over a Unix domain stream socket.
pub(super) fn run_uds(
    spec: &RunSpec,
    wait: SocketWait,
    check: &mut StepCheck<'_>,
) -> Result<RunSamples> {
    let path: PathBuf =
        std::env::temp_dir().join(format!("{}.sock", spec.prefix.replace('/', "_")));
    let _ = std::fs::remove_file(&path);
    let listener = UnixListener::bind(&path)
        .with_context(|| format!("cannot bind a Unix socket at {}", path.display()))?;
    listener
        .set_nonblocking(true)
        .context("non-blocking listener")?;
    let (agents, work) = (spec.agents, spec.work);
    let spin = wait == SocketWait::Spin;
    let client_path = path.clone();
    let result = run_pair(
        "uds",
        spec,
        move |stop: &AtomicBool| {
            let s = accept_one(stop, || listener.accept().map(|(s, _)| s))?;
            s.set_nonblocking(spin).context("stream mode")?;
            Ok(StreamServer::new(Retrying(s), agents))
        },
        || {
            let s = UnixStream::connect(&client_path)
                .with_context(|| format!("connect to {}", client_path.display()))?;
            s.set_nonblocking(spin).context("stream mode")?;
            Ok(StreamClient::new(Retrying(s), agents, work))
        },
        check,
    );
    let _ = std::fs::remove_file(&path);
    result
}

/// Runs `spec` over TCP loopback with `TCP_NODELAY` on both ends.
pub(super) fn run_tcp(
    spec: &RunSpec,
    wait: SocketWait,
    check: &mut StepCheck<'_>,
) -> Result<RunSamples> {
    let listener = TcpListener::bind("127.0.0.1:0").context("bind TCP on loopback")?;
    let addr = listener.local_addr().context("TCP listener address")?;
    listener
        .set_nonblocking(true)
        .context("non-blocking listener")?;
    let (agents, work) = (spec.agents, spec.work);
    let spin = wait == SocketWait::Spin;
    run_pair(
        "tcp",
        spec,
        move |stop: &AtomicBool| {
            let s = accept_one(stop, || listener.accept().map(|(s, _)| s))?;
            s.set_nodelay(true).context("TCP_NODELAY")?;
            s.set_nonblocking(spin).context("stream mode")?;
            Ok(StreamServer::new(Retrying(s), agents))
        },
        || {
            let s = TcpStream::connect(addr).with_context(|| format!("connect to {addr}"))?;
            s.set_nodelay(true).context("TCP_NODELAY")?;
            s.set_nonblocking(spin).context("stream mode")?;
            Ok(StreamClient::new(Retrying(s), agents, work))
        },
        check,
    )
}
