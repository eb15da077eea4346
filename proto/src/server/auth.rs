//! The bearer-token check: [`Auth`] (which token, which paths it guards, the constant-time
//! comparison) and [`RequireToken`], the tower service that applies it in front of every
//! route.
//!
//! The one security boundary of the servers, kept in a file of its own so that what it
//! guards and how can be read, and tested, without the serving around it.

use std::fmt;
use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};

use subtle::ConstantTimeEq;
use tonic::body::Body;
use tonic::codegen::Service;
use tonic::codegen::http;
use tonic::{Request, Status};
use tracing::warn;

use crate::error::Error;

/// The state-changing rpcs, as HTTP/2 paths. [`Auth`] guards these; every other rpc is
/// read-only and open.
pub const STATE_CHANGING_METHODS: &[&str] = &[
    "/mscv.v1.PolicyService/PublishPolicy",
    "/mscv.v1.ReplayService/Insert",
    "/mscv.v1.ModelService/PublishModel",
    "/mscv.v1.ModelService/RollBack",
];

/// The bearer-token check in front of the state-changing rpcs.
///
/// Without a token ([`Auth::open`], the default) every rpc is open, which suits a single machine
/// where the servers listen on loopback. With one, a call to a path in
/// [`STATE_CHANGING_METHODS`] (or one added with [`Auth::protect`]) must carry the metadata
/// `authorization: Bearer <token>`, or it is answered UNAUTHENTICATED before the service sees it.
#[derive(Clone, Default)]
pub struct Auth {
    token: Option<Arc<[u8]>>,
    extra_protected: Vec<Arc<str>>,
}

impl fmt::Debug for Auth {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        // Never print the token.
        f.debug_struct("Auth")
            .field("token", &self.token.as_ref().map(|_| "<redacted>"))
            .field("extra_protected", &self.extra_protected)
            .finish()
    }
}

impl Auth {
    /// No token: every rpc is open.
    pub fn open() -> Self {
        Self::default()
    }

    /// A token when `Some`, open when `None`; the shape of an optional `token` config field.
    pub fn new(token: Option<String>) -> Result<Self, Error> {
        match token {
            Some(t) => Self::with_token(t),
            None => Ok(Self::open()),
        }
    }

    /// Requires `token` on the state-changing rpcs. The token must be non-empty printable ASCII
    /// without spaces, so that it travels in a header unchanged.
    pub fn with_token(token: impl AsRef<str>) -> Result<Self, Error> {
        let token = validate_token(token.as_ref())?;
        Ok(Auth {
            token: Some(Arc::from(token.as_bytes())),
            extra_protected: Vec::new(),
        })
    }

    /// Also guards `path` (`/package.Service/Method`), for services defined outside this crate.
    pub fn protect(mut self, path: impl Into<Arc<str>>) -> Self {
        self.extra_protected.push(path.into());
        self
    }

    /// Whether a token is configured.
    pub fn is_enabled(&self) -> bool {
        self.token.is_some()
    }

    /// Whether calls to `path` need the token (when one is configured).
    pub fn is_protected(&self, path: &str) -> bool {
        STATE_CHANGING_METHODS.contains(&path) || self.extra_protected.iter().any(|p| **p == *path)
    }

    /// Checks an `authorization` header value; `Ok` when no token is configured.
    ///
    /// The token comparison is constant-time in the token's content, so response timing does not
    /// reveal how much of a guess was right. (A guess of the wrong length fails at once: the
    /// length is not the secret.)
    pub fn check_authorization(&self, value: Option<&[u8]>) -> Result<(), Error> {
        let Some(token) = &self.token else {
            return Ok(());
        };
        let presented = value.and_then(|v| {
            // The scheme name is case-insensitive (RFC 7235, section 2.1).
            let (scheme, rest) = v.split_at_checked(7)?;
            scheme.eq_ignore_ascii_case(b"bearer ").then_some(rest)
        });
        match presented {
            Some(p) if bool::from(p.ct_eq(token)) => Ok(()),
            _ => Err(Error::Unauthenticated),
        }
    }

    /// Checks a request's metadata, for services that authenticate inside a handler (e.g. when
    /// wired in-process without [`serve`](super::serve)).
    pub fn check<T>(&self, request: &Request<T>) -> Result<(), Status> {
        let value = request
            .metadata()
            .get("authorization")
            .map(|v| v.as_bytes());
        self.check_authorization(value).map_err(Status::from)
    }
}

/// A token must fit in an HTTP header value untouched: visible ASCII, no spaces.
pub(crate) fn validate_token(token: &str) -> Result<&str, Error> {
    if token.is_empty() {
        return Err(Error::BadToken("empty"));
    }
    if !token.bytes().all(|b| b.is_ascii_graphic()) {
        return Err(Error::BadToken("not printable ascii without spaces"));
    }
    Ok(token)
}

/// Wraps a service so that calls to the paths [`Auth`] guards are answered UNAUTHENTICATED
/// unless they carry the token. [`serve`](super::serve) puts it in front of all routes, so a
/// service cannot be added unguarded; it is public for servers that assemble their own stack.
#[derive(Clone, Debug)]
pub struct RequireToken<S> {
    inner: S,
    auth: Auth,
}

impl<S> RequireToken<S> {
    pub fn new(inner: S, auth: Auth) -> Self {
        RequireToken { inner, auth }
    }
}

impl<S, B> Service<http::Request<B>> for RequireToken<S>
where
    S: Service<http::Request<B>, Response = http::Response<Body>>,
    S::Future: Send + 'static,
    S::Error: Send + 'static,
{
    type Response = http::Response<Body>;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, Self::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        if self.auth.is_enabled() && self.auth.is_protected(req.uri().path()) {
            let value = req
                .headers()
                .get(http::header::AUTHORIZATION)
                .map(|v| v.as_bytes());
            if let Err(err) = self.auth.check_authorization(value) {
                warn!(path = req.uri().path(), "refusing unauthenticated call");
                let response = Status::from(err).into_http();
                return Box::pin(std::future::ready(Ok(response)));
            }
        }
        Box::pin(self.inner.call(req))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auth_accepts_only_the_exact_bearer_token() {
        let auth = Auth::with_token("s3cret").unwrap();
        assert!(auth.check_authorization(Some(b"Bearer s3cret")).is_ok());
        assert!(auth.check_authorization(Some(b"bearer s3cret")).is_ok());
        for bad in [
            &b"Bearer s3cre"[..],
            b"Bearer s3cret2",
            b"Bearer S3cret",
            b"Basic s3cret",
            b"s3cret",
            b"Bearer",
            b"",
        ] {
            assert!(
                matches!(
                    auth.check_authorization(Some(bad)),
                    Err(Error::Unauthenticated)
                ),
                "{bad:?}"
            );
        }
        assert!(auth.check_authorization(None).is_err());
        assert!(Auth::open().check_authorization(None).is_ok());
    }

    #[test]
    fn auth_guards_only_state_changing_paths() {
        let auth = Auth::with_token("t").unwrap().protect("/x.Y/Z");
        assert!(auth.is_protected("/mscv.v1.PolicyService/PublishPolicy"));
        assert!(auth.is_protected("/mscv.v1.ReplayService/Insert"));
        assert!(auth.is_protected("/mscv.v1.ModelService/PublishModel"));
        assert!(auth.is_protected("/mscv.v1.ModelService/RollBack"));
        assert!(auth.is_protected("/x.Y/Z"));
        assert!(!auth.is_protected("/mscv.v1.PolicyService/Act"));
        assert!(!auth.is_protected("/grpc.health.v1.Health/Check"));
    }

    #[test]
    fn tokens_that_cannot_travel_in_a_header_are_refused() {
        assert!(matches!(Auth::with_token(""), Err(Error::BadToken(_))));
        assert!(matches!(Auth::with_token("a b"), Err(Error::BadToken(_))));
        assert!(matches!(Auth::with_token("é"), Err(Error::BadToken(_))));
        assert!(Auth::new(None).unwrap().check_authorization(None).is_ok());
    }

    #[test]
    fn debug_never_prints_the_token() {
        let auth = Auth::with_token("s3cret").unwrap();
        assert!(!format!("{auth:?}").contains("s3cret"));
    }
}
