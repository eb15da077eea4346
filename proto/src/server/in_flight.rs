//! Calls in flight, bounded per rpc group: in all and per client address, a place held from
//! the moment a call is admitted until its response has been sent (or the client went away).
//!
//! What such a call costs is mostly its answer: a sampling call's tens of MiB sit in the
//! response body until the client reads them, and a client that does not read holds them as
//! long as HTTP/2 flow control lets it. Counting the calls in the handler would let any number
//! of such answers pile up; counting until the body is dropped bounds them.

use std::collections::HashMap;
use std::future::Future;
use std::net::IpAddr;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};

use tonic::body::Body;
use tonic::codegen::Service;
use tonic::codegen::http;
use tonic::transport::server::{TcpConnectInfo, TlsConnectInfo};

/// A bound on calls in flight for a group of rpcs (say "sampling"), shared by those rpcs.
#[derive(Debug)]
pub struct InFlight {
    what: &'static str,
    /// The config keys that set the limits, named in refusals.
    keys: (&'static str, &'static str),
    max_calls: usize,
    max_per_client: usize,
    state: Mutex<Counts>,
}

#[derive(Debug, Default)]
struct Counts {
    total: usize,
    /// Clients without an address (an in-process transport) share the `None` entry.
    by_client: HashMap<Option<IpAddr>, usize>,
}

/// A call's place; given back when dropped, however the call ends.
#[derive(Debug)]
pub struct Place {
    of: Arc<InFlight>,
    client: Option<IpAddr>,
}

impl InFlight {
    /// `what` names the group in refusals and metrics; `keys` are the settings of the two
    /// limits, for the refusal to name (e.g. `("sampling.max_calls", "sampling.max_calls_per_client")`).
    pub fn new(
        what: &'static str,
        keys: (&'static str, &'static str),
        max_calls: usize,
        max_per_client: usize,
    ) -> Arc<Self> {
        Arc::new(InFlight {
            what,
            keys,
            max_calls,
            max_per_client,
            state: Mutex::new(Counts::default()),
        })
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Counts> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Calls in flight now, in all.
    pub fn in_flight(&self) -> usize {
        self.lock().total
    }

    /// A place for one call from `client`, or RESOURCE_EXHAUSTED saying which limit is full.
    pub fn admit(self: &Arc<Self>, client: Option<IpAddr>) -> Result<Place, tonic::Status> {
        let mut c = self.lock();
        let mine = c.by_client.get(&client).copied().unwrap_or(0);
        let refusal = if mine >= self.max_per_client {
            Some(format!(
                "{mine} {} calls from {} are in flight, the most one client may have ({} = {}); \
                 retry when one returns",
                self.what,
                client.map_or_else(|| "this client".to_string(), |ip| ip.to_string()),
                self.keys.1,
                self.max_per_client
            ))
        } else if c.total >= self.max_calls {
            Some(format!(
                "{} {} calls are in flight, this server's limit ({} = {}); retry with backoff",
                c.total, self.what, self.keys.0, self.max_calls
            ))
        } else {
            None
        };
        if let Some(why) = refusal {
            drop(c);
            metrics::counter!("mscv_grpc_refused_total", "reason" => "in_flight", "group" => self.what)
                .increment(1);
            return Err(tonic::Status::resource_exhausted(why));
        }
        c.total += 1;
        *c.by_client.entry(client).or_insert(0) += 1;
        Ok(Place {
            of: self.clone(),
            client,
        })
    }
}

impl Drop for Place {
    fn drop(&mut self) {
        let mut c = self.of.lock();
        c.total = c.total.saturating_sub(1);
        if let Some(n) = c.by_client.get_mut(&self.client) {
            *n = n.saturating_sub(1);
            if *n == 0 {
                c.by_client.remove(&self.client);
            }
        }
    }
}

/// Admits the calls of each bounded rpc through its [`InFlight`] and keeps the place in the
/// response body; other rpcs pass untouched.
#[derive(Clone, Debug)]
pub struct Limited<S> {
    inner: S,
    rules: Arc<[(String, Arc<InFlight>)]>,
}

impl<S> Limited<S> {
    /// `rules`: full rpc paths (`/mscv.v1.ReplayService/SampleWindows`) and their bound.
    pub fn new(inner: S, rules: Vec<(String, Arc<InFlight>)>) -> Self {
        Limited {
            inner,
            rules: rules.into(),
        }
    }
}

impl<S> Service<http::Request<Body>> for Limited<S>
where
    S: Service<http::Request<Body>, Response = http::Response<Body>>,
    S::Future: Send + 'static,
    S::Error: Send + 'static,
{
    type Response = http::Response<Body>;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, Self::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<Body>) -> Self::Future {
        let Some(bound) = self
            .rules
            .iter()
            .find(|(path, _)| path == req.uri().path())
            .map(|(_, b)| b.clone())
        else {
            return Box::pin(self.inner.call(req));
        };
        // over TLS the connection's address sits inside the TLS info
        let ext = req.extensions();
        let client = ext
            .get::<TcpConnectInfo>()
            .or_else(|| {
                ext.get::<TlsConnectInfo<TcpConnectInfo>>()
                    .map(|t| t.get_ref())
            })
            .and_then(|i| i.remote_addr())
            .map(|a| a.ip());
        match bound.admit(client) {
            Err(status) => Box::pin(std::future::ready(Ok(status.into_http()))),
            Ok(place) => {
                let call = self.inner.call(req);
                Box::pin(async move {
                    let response = call.await?;
                    Ok(response.map(|body| {
                        Body::new(Holding {
                            body,
                            pending: None,
                            _place: place,
                        })
                    }))
                })
            }
        }
    }
}

/// Largest data frame a [`Holding`] body hands on.
const CHUNK: usize = 64 << 10;

/// A response body that holds its call's place until it is dropped, and hands its data on in
/// frames of at most [`CHUNK`]: tonic encodes a unary answer as one frame, which hyper would
/// move whole into HTTP/2's send buffer as soon as the stream has any window, ending the body
/// (and so the place) while the answer still sits in memory for a client that does not read.
/// In small frames the body ends only when the client has taken nearly all of it.
struct Holding {
    body: Body,
    pending: Option<tonic::codegen::Bytes>,
    _place: Place,
}

impl http_body::Body for Holding {
    type Data = tonic::codegen::Bytes;
    type Error = tonic::Status;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        let me = &mut *self;
        if let Some(rest) = &mut me.pending {
            let chunk = rest.split_to(rest.len().min(CHUNK));
            if rest.is_empty() {
                me.pending = None;
            }
            return Poll::Ready(Some(Ok(http_body::Frame::data(chunk))));
        }
        match Pin::new(&mut me.body).poll_frame(cx) {
            Poll::Ready(Some(Ok(frame))) => match frame.into_data() {
                Ok(mut data) if data.len() > CHUNK => {
                    let chunk = data.split_to(CHUNK);
                    me.pending = Some(data);
                    Poll::Ready(Some(Ok(http_body::Frame::data(chunk))))
                }
                Ok(data) => Poll::Ready(Some(Ok(http_body::Frame::data(data)))),
                Err(frame) => Poll::Ready(Some(Ok(frame))),
            },
            other => other,
        }
    }

    fn is_end_stream(&self) -> bool {
        self.pending.is_none() && self.body.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        let pending = self.pending.as_ref().map_or(0, |p| p.len() as u64);
        let inner = self.body.size_hint();
        let mut hint = http_body::SizeHint::new();
        hint.set_lower(inner.lower() + pending);
        if let Some(upper) = inner.upper() {
            hint.set_upper(upper + pending);
        }
        hint
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn calls_are_bounded_per_client_and_in_all_and_places_come_back() {
        let bound = InFlight::new("sampling", ("s.max", "s.per_client"), 3, 2);
        let a: IpAddr = "10.0.0.1".parse().unwrap();
        let b: IpAddr = "10.0.0.2".parse().unwrap();
        let a1 = bound.admit(Some(a)).unwrap();
        let _a2 = bound.admit(Some(a)).unwrap();
        let e = bound.admit(Some(a)).unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        assert!(e.message().contains("s.per_client = 2"), "{}", e.message());
        let _b1 = bound.admit(Some(b)).unwrap();
        let e = bound.admit(Some(b)).unwrap_err();
        assert!(e.message().contains("s.max = 3"), "{}", e.message());
        assert_eq!(bound.in_flight(), 3);
        drop(a1);
        bound.admit(Some(b)).unwrap();
    }
}
