//! The gRPC listener: the server's own accept loop, with a connection limit, an idle timeout per
//! connection and TCP_NODELAY, and the process's open-file limit.
//!
//! tonic's own incoming stream retries a failed `accept` at once: out of file descriptors, the
//! pending connection stays in the backlog, the listener stays readable, and the server spins at
//! full CPU without a word. Here an accept error backs off and is logged, and a connection over the
//! limit is accepted and closed at once (counted and logged), so the server keeps answering and
//! keeps descriptors for its own work.
//!
//! A connection is idle when nothing has been read from it or written to it for the idle timeout
//! and no call on it is open (a call counts from its headers to the end of its response, so a
//! long forward or a quiet stream does not count as idle). An idle connection is closed.

use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use futures_util::Stream;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio::time::{Instant, Sleep};
use tonic::codegen::http;
use tonic::transport::server::{Connected, TcpConnectInfo};

use super::telemetry::Telemetry;

/// File descriptors kept for everything but client connections (listeners, `/metrics`, the model
/// files, the runtime's own).
pub const FD_RESERVE: u64 = 64;
/// First and longest pause after a failed `accept`.
const BACKOFF_MIN: Duration = Duration::from_millis(5);
const BACKOFF_MAX: Duration = Duration::from_secs(1);
/// At most one warning per this interval about refused connections or accept errors.
const LOG_EVERY: Duration = Duration::from_secs(10);

/// Raises the soft `RLIMIT_NOFILE` to the hard limit and returns the soft limit now in force.
pub fn raise_fd_limit() -> io::Result<u64> {
    let (soft, hard) = rlimit::Resource::NOFILE.get()?;
    if soft < hard {
        rlimit::Resource::NOFILE.set(hard, hard)?;
    }
    Ok(rlimit::Resource::NOFILE.get()?.0)
}

/// The connection limit that fits in the open-file limit: at most `wanted`, and never more than the
/// soft limit less [`FD_RESERVE`] (a limit the process cannot honour would fail as EMFILE instead).
pub fn fitting_connection_limit(wanted: usize) -> usize {
    match rlimit::Resource::NOFILE.get() {
        Ok((soft, _)) => {
            let fits = soft.saturating_sub(FD_RESERVE).max(1);
            wanted.min(usize::try_from(fits).unwrap_or(usize::MAX))
        }
        Err(_) => wanted,
    }
}

/// Calls open on one connection (shared by the connection and its calls' guards).
#[derive(Default)]
pub struct ConnState {
    calls: AtomicUsize,
}

/// What each call's request extensions carry about its connection (tonic puts it there).
#[derive(Clone)]
pub struct ConnInfo {
    pub tcp: TcpConnectInfo,
    state: Arc<ConnState>,
}

/// An accepted connection: the TCP stream, its slot under the connection limit, and its idle timer.
pub struct Conn {
    stream: TcpStream,
    info: ConnInfo,
    idle_timeout: Duration,
    idle: Pin<Box<Sleep>>,
    telemetry: Arc<Telemetry>,
    _slot: OwnedSemaphorePermit,
}

impl Conn {
    fn touch(&mut self) {
        self.idle.as_mut().reset(Instant::now() + self.idle_timeout);
    }

    /// Whether the idle timeout has passed with no call open (registers the timer's waker if not).
    fn idle_expired(&mut self, cx: &mut Context<'_>) -> bool {
        loop {
            if self.idle.as_mut().poll(cx).is_pending() {
                return false;
            }
            if self.info.state.calls.load(Ordering::Acquire) == 0 {
                return true;
            }
            self.touch();
        }
    }
}

impl Drop for Conn {
    fn drop(&mut self) {
        self.telemetry.connections_open.decrement(1.0);
    }
}

impl Connected for Conn {
    type ConnectInfo = ConnInfo;

    fn connect_info(&self) -> ConnInfo {
        self.info.clone()
    }
}

impl AsyncRead for Conn {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        match Pin::new(&mut self.stream).poll_read(cx, buf) {
            Poll::Ready(result) => {
                self.touch();
                Poll::Ready(result)
            }
            // The server always has a read pending on a connection, so this is where the idle
            // timer is watched.
            Poll::Pending if self.idle_expired(cx) => {
                self.telemetry.connections_idle_closed.increment(1);
                tracing::debug!(peer = ?self.info.tcp.remote_addr(), "closing an idle connection");
                Poll::Ready(Err(io::Error::new(
                    io::ErrorKind::TimedOut,
                    "connection idle for too long",
                )))
            }
            Poll::Pending => Poll::Pending,
        }
    }
}

impl AsyncWrite for Conn {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        let polled = Pin::new(&mut self.stream).poll_write(cx, buf);
        if polled.is_ready() {
            self.touch();
        }
        polled
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        let polled = Pin::new(&mut self.stream).poll_write_vectored(cx, bufs);
        if polled.is_ready() {
            self.touch();
        }
        polled
    }

    fn is_write_vectored(&self) -> bool {
        self.stream.is_write_vectored()
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.stream).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.stream).poll_shutdown(cx)
    }
}

/// How the accept loop treats connections.
#[derive(Clone, Copy, Debug)]
pub struct ConnLimits {
    pub max_connections: usize,
    pub idle_timeout: Duration,
}

struct Acceptor {
    listener: TcpListener,
    slots: Arc<Semaphore>,
    limits: ConnLimits,
    telemetry: Arc<Telemetry>,
    backoff: Duration,
    /// Refusals and accept errors since the last warning, and when that was.
    unreported: (u64, u64),
    reported_at: Option<Instant>,
}

impl Acceptor {
    fn report(&mut self) {
        let (refused, errors) = self.unreported;
        if refused + errors == 0 || self.reported_at.is_some_and(|t| t.elapsed() < LOG_EVERY) {
            return;
        }
        tracing::warn!(
            refused,
            accept_errors = errors,
            max_connections = self.limits.max_connections,
            "connections refused: the connection limit is reached or the process is out of \
             file descriptors"
        );
        self.unreported = (0, 0);
        self.reported_at = Some(Instant::now());
    }

    async fn next(&mut self) -> Conn {
        loop {
            let (stream, _) = match self.listener.accept().await {
                Ok(accepted) => {
                    self.backoff = BACKOFF_MIN;
                    accepted
                }
                Err(e) => {
                    // Out of descriptors (EMFILE/ENFILE), out of memory, or a connection reset
                    // before it was taken: pause, growing, so that a listener that stays readable
                    // cannot make this loop spin.
                    self.telemetry.accept_errors.increment(1);
                    self.unreported.1 += 1;
                    tracing::debug!(error = %e, "accept failed");
                    self.report();
                    tokio::time::sleep(self.backoff).await;
                    self.backoff = (self.backoff * 2).min(BACKOFF_MAX);
                    continue;
                }
            };
            let Ok(slot) = self.slots.clone().try_acquire_owned() else {
                // Over the limit: closed at once (the client sees the connection end and may retry
                // elsewhere), instead of holding a descriptor the server may need.
                drop(stream);
                self.telemetry.connections_refused.increment(1);
                self.unreported.0 += 1;
                self.report();
                continue;
            };
            // Without TCP_NODELAY every small response waits for Nagle (~40 ms).
            if let Err(e) = stream.set_nodelay(true) {
                tracing::debug!(error = %e, "cannot set TCP_NODELAY");
            }
            let tcp = TcpConnectInfo {
                local_addr: stream.local_addr().ok(),
                remote_addr: stream.peer_addr().ok(),
            };
            self.telemetry.connections_open.increment(1.0);
            self.report();
            return Conn {
                stream,
                info: ConnInfo {
                    tcp,
                    state: Arc::default(),
                },
                idle_timeout: self.limits.idle_timeout,
                idle: Box::pin(tokio::time::sleep(self.limits.idle_timeout)),
                telemetry: self.telemetry.clone(),
                _slot: slot,
            };
        }
    }
}

/// The connections `listener` accepts, under `limits`, as tonic's `serve_with_incoming` takes them.
/// Dropping the stream closes the listener.
pub fn incoming(
    listener: TcpListener,
    limits: ConnLimits,
    telemetry: Arc<Telemetry>,
) -> impl Stream<Item = Result<Conn, io::Error>> {
    let acceptor = Acceptor {
        listener,
        slots: Arc::new(Semaphore::new(limits.max_connections)),
        limits,
        telemetry,
        backoff: BACKOFF_MIN,
        unreported: (0, 0),
        reported_at: None,
    };
    futures_util::stream::unfold(acceptor, |mut acceptor| async move {
        let conn = acceptor.next().await;
        Some((Ok(conn), acceptor))
    })
}

/// A tower layer that counts each call as open on its connection until its response ends, so that
/// the idle timeout spares connections with calls in flight.
#[derive(Clone, Copy, Default)]
pub struct CallsLayer;

impl<S> tower::Layer<S> for CallsLayer {
    type Service = Calls<S>;

    fn layer(&self, inner: S) -> Calls<S> {
        Calls { inner }
    }
}

#[derive(Clone)]
pub struct Calls<S> {
    inner: S,
}

/// One open call; dropped with the response body (or the call, if it never answers).
struct CallGuard(Arc<ConnState>);

impl Drop for CallGuard {
    fn drop(&mut self) {
        self.0.calls.fetch_sub(1, Ordering::AcqRel);
    }
}

fn conn_state<B>(request: &http::Request<B>) -> Option<Arc<ConnState>> {
    let ext = request.extensions();
    ext.get::<ConnInfo>()
        .or_else(|| {
            ext.get::<tonic::transport::server::TlsConnectInfo<ConnInfo>>()
                .map(|tls| tls.get_ref())
        })
        .map(|info| info.state.clone())
}

impl<S, B> tower::Service<http::Request<B>> for Calls<S>
where
    S: tower::Service<http::Request<B>, Response = http::Response<tonic::body::Body>>,
    S::Future: Send + 'static,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<S::Response, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: http::Request<B>) -> Self::Future {
        let guard = conn_state(&request).map(|state| {
            state.calls.fetch_add(1, Ordering::AcqRel);
            CallGuard(state)
        });
        let response = self.inner.call(request);
        Box::pin(async move {
            let response = response.await?;
            Ok(match guard {
                Some(guard) => response.map(|body| {
                    tonic::body::Body::new(GuardedBody {
                        inner: body,
                        _guard: guard,
                    })
                }),
                None => response,
            })
        })
    }
}

/// A response body that keeps its call counted until it is dropped.
struct GuardedBody {
    inner: tonic::body::Body,
    _guard: CallGuard,
}

impl http_body::Body for GuardedBody {
    type Data = <tonic::body::Body as http_body::Body>::Data;
    type Error = <tonic::body::Body as http_body::Body>::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        Pin::new(&mut self.inner).poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}
