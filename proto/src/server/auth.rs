//! Access by role: which credential may call which rpc ([`need`]), the credentials a server
//! accepts ([`Auth`]), who a call came from ([`Caller`]), and [`RequireToken`], the tower
//! service that decides every call before a service sees it.
//!
//! The one security boundary of the servers, kept in a file of its own so that what it
//! guards and how can be read, and tested, without the serving around it.
//!
//! Roles ([`Role`]): an **actor** inserts segments under the actor ids its token lists; the
//! **learner** takes batches, publishes policies and rolls the model trainer back; the
//! **model trainer** samples replay and publishes models; a **reader** acts with the policy and
//! reads snapshots and statistics. Reading is open unless the server is given a read token.
//! A token is held by the server as its SHA-256 digest ([`Credential`]), so that a server can
//! check a token it could not present itself.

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

/// What a credential lets its holder do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Role {
    /// Inserts segments, under the actor ids its token lists.
    Actor,
    /// Takes batches (GetBatch), publishes policies, rolls the model trainer back.
    Learner,
    /// Samples windows and transitions, publishes models.
    Trainer,
    /// Reads (Act, snapshots, Status, Stats); only checked where a read token is configured.
    Reader,
}

impl Role {
    /// The role's name in messages and flags.
    pub fn name(self) -> &'static str {
        match self {
            Role::Actor => "actor",
            Role::Learner => "learner",
            Role::Trainer => "model trainer",
            Role::Reader => "reader",
        }
    }

    /// The flag that gives a server this role's credential.
    pub fn flag(self) -> &'static str {
        match self {
            Role::Actor => "--actor-tokens-file",
            Role::Learner => "--learner-token-file",
            Role::Trainer => "--trainer-token-file",
            Role::Reader => "--read-token-file",
        }
    }
}

impl fmt::Display for Role {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// What a call to one rpc needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Need {
    /// Nothing, ever: health and reflection, which orchestrators probe without credentials.
    Open,
    /// A reader: open unless the server has a read token, then any credential it knows.
    Read,
    /// A credential of one of these roles.
    Roles(&'static [Role]),
}

const LEARNER: &[Role] = &[Role::Learner];
const TRAINER: &[Role] = &[Role::Trainer];
const ACTOR: &[Role] = &[Role::Actor];
const SAMPLER: &[Role] = &[Role::Trainer, Role::Learner];

/// Every rpc of `mscv.v1`, with what it needs. A path of `mscv.v1` that is not here needs a
/// credential nobody has (`need` fails closed), and a test checks the table against the schema,
/// so that a new rpc cannot be served unguarded by forgetting it.
pub const METHODS: &[(&str, Need)] = &[
    ("/mscv.v1.ReplayService/Insert", Need::Roles(ACTOR)),
    ("/mscv.v1.ReplayService/GetBatch", Need::Roles(LEARNER)),
    ("/mscv.v1.ReplayService/SampleWindows", Need::Roles(SAMPLER)),
    (
        "/mscv.v1.ReplayService/SampleTransitions",
        Need::Roles(SAMPLER),
    ),
    ("/mscv.v1.ReplayService/Stats", Need::Read),
    ("/mscv.v1.PolicyService/PublishPolicy", Need::Roles(LEARNER)),
    ("/mscv.v1.PolicyService/WatchPolicy", Need::Read),
    ("/mscv.v1.PolicyService/GetPolicy", Need::Read),
    ("/mscv.v1.PolicyService/Act", Need::Read),
    ("/mscv.v1.PolicyService/Status", Need::Read),
    ("/mscv.v1.ModelService/PublishModel", Need::Roles(TRAINER)),
    ("/mscv.v1.ModelService/RollBack", Need::Roles(LEARNER)),
    ("/mscv.v1.ModelService/WatchModel", Need::Read),
    ("/mscv.v1.ModelService/GetModel", Need::Read),
];

/// The rpcs that change or consume state: every one that needs a role.
pub const STATE_CHANGING_METHODS: &[&str] = &[
    "/mscv.v1.ReplayService/Insert",
    "/mscv.v1.ReplayService/GetBatch",
    "/mscv.v1.PolicyService/PublishPolicy",
    "/mscv.v1.ModelService/PublishModel",
    "/mscv.v1.ModelService/RollBack",
];

/// What a call to `path` needs: from [`METHODS`]; an unknown `mscv.v1` path needs a role no
/// credential has; any other path (health, reflection) is open.
pub fn need(path: &str) -> Need {
    if let Some((_, n)) = METHODS.iter().find(|(p, _)| *p == path) {
        return *n;
    }
    if path.starts_with("/mscv.v1.") {
        Need::Roles(&[])
    } else {
        Need::Open
    }
}

/// The actor ids one actor token may insert under: `lo..=hi`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ActorIds {
    pub lo: u32,
    pub hi: u32,
}

impl ActorIds {
    /// Every id.
    pub const ANY: ActorIds = ActorIds {
        lo: 0,
        hi: u32::MAX,
    };

    pub fn contains(self, id: u32) -> bool {
        (self.lo..=self.hi).contains(&id)
    }
}

impl fmt::Display for ActorIds {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match (self.lo, self.hi) {
            (0, u32::MAX) => f.write_str("*"),
            (lo, hi) if lo == hi => write!(f, "{lo}"),
            (lo, hi) => write!(f, "{lo}-{hi}"),
        }
    }
}

impl std::str::FromStr for ActorIds {
    type Err = String;

    /// `*`, `7` or `0-7`.
    fn from_str(s: &str) -> Result<Self, String> {
        let s = s.trim();
        if s == "*" {
            return Ok(ActorIds::ANY);
        }
        let id = |t: &str| {
            t.trim()
                .parse::<u32>()
                .map_err(|_| format!("{t:?} is not an actor id (0 to {})", u32::MAX))
        };
        let (lo, hi) = match s.split_once('-') {
            Some((lo, hi)) => (id(lo)?, id(hi)?),
            None => (id(s)?, id(s)?),
        };
        if lo > hi {
            return Err(format!("{s:?}: the range is empty ({lo} > {hi})"));
        }
        Ok(ActorIds { lo, hi })
    }
}

/// A token as a server holds it: its SHA-256 digest.
#[derive(Clone, PartialEq, Eq)]
pub struct Credential([u8; 32]);

impl fmt::Debug for Credential {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        // the digest is not the secret, but there is nothing to learn from it in a log
        f.write_str("Credential(<digest>)")
    }
}

/// The prefix of a token's digest written in place of the token.
pub const DIGEST_PREFIX: &str = "sha256:";

impl Credential {
    /// The credential of `token` (non-empty printable ASCII without spaces).
    pub fn of_token(token: &str) -> Result<Self, Error> {
        Ok(Credential(sha256(validate_token(token)?.as_bytes())))
    }

    /// A token, or its digest as `sha256:<64 hex digits>`: the form a server's credential
    /// files hold, so that a server can check a token without holding it.
    pub fn parse(text: &str) -> Result<Self, Error> {
        match text.strip_prefix(DIGEST_PREFIX) {
            Some(hex) => parse_digest(hex).map(Credential),
            None => Self::of_token(text),
        }
    }

    /// `sha256:<hex>`, what [`Credential::parse`] reads back.
    pub fn digest_text(&self) -> String {
        let mut s = String::from(DIGEST_PREFIX);
        for b in self.0 {
            s.push_str(&format!("{b:02x}"));
        }
        s
    }

    fn matches(&self, presented: &[u8; 32]) -> bool {
        bool::from(self.0.ct_eq(presented))
    }
}

fn sha256(bytes: &[u8]) -> [u8; 32] {
    let d = ring::digest::digest(&ring::digest::SHA256, bytes);
    let mut out = [0u8; 32];
    out.copy_from_slice(d.as_ref());
    out
}

fn parse_digest(hex: &str) -> Result<[u8; 32], Error> {
    let hex = hex.trim();
    if hex.len() != 64 || !hex.bytes().all(|b| b.is_ascii_hexdigit()) {
        return Err(Error::BadToken("a sha256: digest needs 64 hex digits"));
    }
    let mut out = [0u8; 32];
    for (i, byte) in out.iter_mut().enumerate() {
        *byte = u8::from_str_radix(&hex[2 * i..2 * i + 2], 16)
            .map_err(|_| Error::BadToken("a sha256: digest needs 64 hex digits"))?;
    }
    Ok(out)
}

/// Who a call came from, as [`RequireToken`] found it: put in the request's extensions for
/// handlers that decide more (Insert checks the actor ids). A handler reads it with
/// [`Caller::of`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Caller {
    /// The role of the credential presented; `None` when none was needed and none matched.
    pub role: Option<Role>,
    /// The actor ids this caller may insert under.
    pub actor_ids: Option<ActorIds>,
}

impl Caller {
    /// A server without access control: anyone may do anything.
    pub const ANYONE: Caller = Caller {
        role: None,
        actor_ids: Some(ActorIds::ANY),
    };

    /// The caller of `request`: what [`RequireToken`] recorded, or [`Caller::ANYONE`] for a
    /// request that did not pass through it (a service wired in-process, without a server).
    pub fn of<T>(request: &Request<T>) -> Caller {
        request
            .extensions()
            .get::<Caller>()
            .copied()
            .unwrap_or(Caller::ANYONE)
    }

    /// Whether this caller may insert segments under `actor_id`.
    pub fn may_act_as(&self, actor_id: u32) -> bool {
        self.actor_ids.is_some_and(|ids| ids.contains(actor_id))
    }
}

/// Why a call was refused.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Refusal {
    /// No credential, or one this server does not know.
    Unauthenticated { path: String },
    /// A credential of another role.
    WrongRole {
        path: String,
        needs: &'static [Role],
        presented: Role,
    },
}

impl Refusal {
    pub fn into_status(self) -> Status {
        match self {
            Refusal::Unauthenticated { path } => Status::unauthenticated(format!(
                "{path}: missing or unknown bearer token (authorization: Bearer TOKEN)"
            )),
            Refusal::WrongRole {
                path,
                needs,
                presented,
            } => {
                let needs = match needs {
                    [] => "a credential this server does not issue".to_string(),
                    roles => roles
                        .iter()
                        .map(|r| format!("the {r}'s"))
                        .collect::<Vec<_>>()
                        .join(" or "),
                };
                Status::permission_denied(format!(
                    "{path} needs {needs} credential; the caller presented the {presented}'s"
                ))
            }
        }
    }
}

/// The credentials a server accepts, by role.
///
/// [`Auth::open`] (the default): no access control, which suits a single machine where the
/// servers listen on loopback ([`super::check_exposure`] refuses it beyond). [`Auth::with_token`]:
/// one token for every role, the single-token setup of earlier versions. [`Auth::roles`] and
/// the setters: a credential per role, each rpc open only to the roles [`need`] names.
#[derive(Clone, Default)]
pub struct Auth {
    /// One token for every role (earlier versions' single token).
    any_role: Vec<Credential>,
    learner: Vec<Credential>,
    trainer: Vec<Credential>,
    reader: Vec<Credential>,
    actors: Vec<(ActorIds, Credential)>,
    extra: Vec<(Arc<str>, Need)>,
}

impl fmt::Debug for Auth {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        // never print a credential, not even its digest: counts say what a reader needs
        f.debug_struct("Auth")
            .field("any_role", &self.any_role.len())
            .field("learner", &self.learner.len())
            .field("trainer", &self.trainer.len())
            .field("reader", &self.reader.len())
            .field("actors", &self.actors.len())
            .field("extra", &self.extra)
            .finish()
    }
}

impl Auth {
    /// No access control: every rpc is open.
    pub fn open() -> Self {
        Self::default()
    }

    /// One token for every role when `Some`, open when `None`.
    pub fn new(token: Option<String>) -> Result<Self, Error> {
        match token {
            Some(t) => Self::with_token(t),
            None => Ok(Self::open()),
        }
    }

    /// One token for every role: whoever holds it may do anything.
    pub fn with_token(token: impl AsRef<str>) -> Result<Self, Error> {
        Ok(Auth {
            any_role: vec![Credential::of_token(token.as_ref())?],
            ..Self::default()
        })
    }

    /// Access by role, with no credential yet (every rpc that needs a role is refused until
    /// one is added; reads stay open until [`Auth::reader`]).
    pub fn roles() -> Self {
        Self::default()
    }

    /// Accepts `credential` for `role` (for [`Role::Actor`], under every actor id: use
    /// [`Auth::actor`] to scope it).
    pub fn grant(mut self, role: Role, credential: Credential) -> Self {
        match role {
            Role::Actor => self.actors.push((ActorIds::ANY, credential)),
            Role::Learner => self.learner.push(credential),
            Role::Trainer => self.trainer.push(credential),
            Role::Reader => self.reader.push(credential),
        }
        self
    }

    /// Accepts `credential` for inserting under `ids`.
    pub fn actor(mut self, ids: ActorIds, credential: Credential) -> Self {
        self.actors.push((ids, credential));
        self
    }

    /// Also guards `path` (`/package.Service/Method`), for services defined outside this
    /// crate: it needs one of `roles`.
    pub fn protect(mut self, path: impl Into<Arc<str>>, roles: &'static [Role]) -> Self {
        self.extra.push((path.into(), Need::Roles(roles)));
        self
    }

    /// Whether any credential is configured: without one every rpc is open.
    pub fn is_enabled(&self) -> bool {
        !(self.any_role.is_empty()
            && self.learner.is_empty()
            && self.trainer.is_empty()
            && self.reader.is_empty()
            && self.actors.is_empty())
    }

    /// Whether this server runs with one token for every role.
    pub fn is_single_token(&self) -> bool {
        !self.any_role.is_empty()
    }

    /// Whether the server holds a credential of `role`.
    pub fn has(&self, role: Role) -> bool {
        !self.any_role.is_empty()
            || match role {
                Role::Actor => !self.actors.is_empty(),
                Role::Learner => !self.learner.is_empty(),
                Role::Trainer => !self.trainer.is_empty(),
                Role::Reader => !self.reader.is_empty(),
            }
    }

    /// Whether calls to `path` need a credential (when any is configured).
    pub fn is_protected(&self, path: &str) -> bool {
        matches!(self.need(path), Need::Roles(_))
    }

    fn need(&self, path: &str) -> Need {
        self.extra
            .iter()
            .find(|(p, _)| **p == *path)
            .map_or_else(|| need(path), |(_, n)| *n)
    }

    /// The role (and actor ids) of a presented token, if this server knows it. Every
    /// credential is compared, so the time taken does not say which one matched.
    fn identify(&self, token: &[u8]) -> Option<Caller> {
        let digest = sha256(token);
        let mut found = None;
        let mut note = |hit: bool, caller: Caller| {
            if hit && found.is_none() {
                found = Some(caller);
            }
        };
        for c in &self.any_role {
            note(c.matches(&digest), Caller::ANYONE);
        }
        let as_role = |role| Caller {
            role: Some(role),
            actor_ids: None,
        };
        for c in &self.learner {
            note(c.matches(&digest), as_role(Role::Learner));
        }
        for c in &self.trainer {
            note(c.matches(&digest), as_role(Role::Trainer));
        }
        for (ids, c) in &self.actors {
            let caller = Caller {
                role: Some(Role::Actor),
                actor_ids: Some(*ids),
            };
            note(c.matches(&digest), caller);
        }
        for c in &self.reader {
            note(c.matches(&digest), as_role(Role::Reader));
        }
        found
    }

    /// Decides a call to `path` carrying the `authorization` header value `value`: who the
    /// caller is, or why it is refused.
    pub fn decide(&self, path: &str, value: Option<&[u8]>) -> Result<Caller, Refusal> {
        if !self.is_enabled() {
            return Ok(Caller::ANYONE);
        }
        let presented = value.and_then(bearer);
        let caller = presented.and_then(|t| self.identify(t));
        let unauthenticated = || Refusal::Unauthenticated {
            path: path.to_string(),
        };
        match self.need(path) {
            Need::Open => Ok(caller.unwrap_or(Caller {
                role: None,
                actor_ids: None,
            })),
            Need::Read if self.reader.is_empty() => Ok(caller.unwrap_or(Caller {
                role: None,
                actor_ids: None,
            })),
            Need::Read => caller.ok_or_else(unauthenticated),
            Need::Roles(needs) => {
                let caller = caller.ok_or_else(unauthenticated)?;
                match caller.role {
                    // the single token of every role
                    None => Ok(caller),
                    Some(role) if needs.contains(&role) => Ok(caller),
                    Some(presented) => Err(Refusal::WrongRole {
                        path: path.to_string(),
                        needs,
                        presented,
                    }),
                }
            }
        }
    }

    /// Checks an `authorization` header value against `path`'s need.
    pub fn check_authorization(&self, path: &str, value: Option<&[u8]>) -> Result<Caller, Status> {
        self.decide(path, value).map_err(Refusal::into_status)
    }

    /// Checks a request's metadata, for services that authenticate inside a handler (wired
    /// without [`serve`](super::serve)); `path` is the rpc's.
    pub fn check<T>(&self, path: &str, request: &Request<T>) -> Result<Caller, Status> {
        let value = request
            .metadata()
            .get("authorization")
            .map(|v| v.as_bytes());
        self.check_authorization(path, value)
    }
}

/// The token of an `authorization: Bearer TOKEN` value; the scheme is case-insensitive
/// (RFC 7235, section 2.1).
fn bearer(value: &[u8]) -> Option<&[u8]> {
    let (scheme, rest) = value.split_at_checked(7)?;
    scheme.eq_ignore_ascii_case(b"bearer ").then_some(rest)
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

/// Wraps a service so that every call is decided by [`Auth`] before the service sees it:
/// refused calls are answered UNAUTHENTICATED or PERMISSION_DENIED, and the caller of an
/// accepted one goes into the request's extensions ([`Caller::of`]). [`serve`](super::serve)
/// puts it in front of all routes, so a service cannot be added unguarded; it is public for
/// servers that assemble their own stack.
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

    fn call(&mut self, mut req: http::Request<B>) -> Self::Future {
        let value = req
            .headers()
            .get(http::header::AUTHORIZATION)
            .map(|v| v.as_bytes());
        match self.auth.decide(req.uri().path(), value) {
            Ok(caller) => {
                req.extensions_mut().insert(caller);
                Box::pin(self.inner.call(req))
            }
            Err(refusal) => {
                warn!(path = req.uri().path(), ?refusal, "refusing call");
                metrics::counter!(
                    "mscv_grpc_refused_total",
                    "reason" => match refusal {
                        Refusal::Unauthenticated { .. } => "unauthenticated",
                        Refusal::WrongRole { .. } => "permission_denied",
                    },
                )
                .increment(1);
                let response = refusal.into_status().into_http();
                Box::pin(std::future::ready(Ok(response)))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cred(t: &str) -> Credential {
        Credential::of_token(t).unwrap()
    }

    fn roles() -> Auth {
        Auth::roles()
            .grant(Role::Learner, cred("learner-t"))
            .grant(Role::Trainer, cred("trainer-t"))
            .actor("0-1".parse().unwrap(), cred("actor-t"))
    }

    fn decide(auth: &Auth, path: &str, token: Option<&str>) -> Result<Caller, Refusal> {
        let value = token.map(|t| format!("Bearer {t}"));
        auth.decide(path, value.as_deref().map(str::as_bytes))
    }

    #[test]
    fn the_single_token_opens_every_role_and_nothing_else_does() {
        let auth = Auth::with_token("s3cret").unwrap();
        for (path, _) in METHODS {
            assert!(decide(&auth, path, Some("s3cret")).is_ok(), "{path}");
        }
        let insert = "/mscv.v1.ReplayService/Insert";
        assert!(
            auth.check_authorization(insert, Some(b"bearer s3cret"))
                .is_ok()
        );
        for bad in [
            &b"Bearer s3cre"[..],
            b"Bearer s3cret2",
            b"Bearer S3cret",
            b"Basic s3cret",
            b"s3cret",
            b"Bearer",
            b"",
        ] {
            let e = auth.check_authorization(insert, Some(bad)).unwrap_err();
            assert_eq!(e.code(), tonic::Code::Unauthenticated, "{bad:?}");
        }
        assert!(auth.check_authorization(insert, None).is_err());
        assert!(Auth::open().check_authorization(insert, None).is_ok());
        // reads stay open without a read token
        assert!(decide(&auth, "/mscv.v1.PolicyService/Act", None).is_ok());
    }

    #[test]
    fn each_role_opens_only_its_own_rpcs() {
        let auth = roles();
        let ok = |path: &str, t: &str| decide(&auth, path, Some(t)).is_ok();
        assert!(ok("/mscv.v1.ReplayService/GetBatch", "learner-t"));
        assert!(!ok("/mscv.v1.ReplayService/GetBatch", "actor-t"));
        assert!(!ok("/mscv.v1.ReplayService/GetBatch", "trainer-t"));
        assert!(ok("/mscv.v1.ReplayService/Insert", "actor-t"));
        assert!(!ok("/mscv.v1.ReplayService/Insert", "learner-t"));
        assert!(ok("/mscv.v1.ModelService/PublishModel", "trainer-t"));
        assert!(!ok("/mscv.v1.ModelService/PublishModel", "actor-t"));
        assert!(!ok("/mscv.v1.ModelService/PublishModel", "learner-t"));
        assert!(ok("/mscv.v1.ModelService/RollBack", "learner-t"));
        assert!(!ok("/mscv.v1.ModelService/RollBack", "actor-t"));
        assert!(!ok("/mscv.v1.ModelService/RollBack", "trainer-t"));
        assert!(ok("/mscv.v1.ReplayService/SampleWindows", "trainer-t"));
        assert!(ok("/mscv.v1.ReplayService/SampleWindows", "learner-t"));
        assert!(!ok("/mscv.v1.ReplayService/SampleWindows", "actor-t"));
        assert!(ok("/mscv.v1.PolicyService/PublishPolicy", "learner-t"));
        assert!(!ok("/mscv.v1.PolicyService/PublishPolicy", "actor-t"));

        // the wrong role is PERMISSION_DENIED, naming both; no token is UNAUTHENTICATED
        let e = decide(&auth, "/mscv.v1.ModelService/RollBack", Some("actor-t"))
            .unwrap_err()
            .into_status();
        assert_eq!(e.code(), tonic::Code::PermissionDenied);
        assert!(
            e.message().contains("learner's") && e.message().contains("actor's"),
            "{}",
            e.message()
        );
        let e = decide(&auth, "/mscv.v1.ReplayService/GetBatch", None)
            .unwrap_err()
            .into_status();
        assert_eq!(e.code(), tonic::Code::Unauthenticated);
        // reads open without a read token, even with no token at all
        assert!(decide(&auth, "/mscv.v1.ReplayService/Stats", None).is_ok());
        assert!(decide(&auth, "/grpc.health.v1.Health/Check", None).is_ok());
    }

    #[test]
    fn an_actor_token_names_the_ids_it_may_insert_under() {
        let auth = roles();
        let caller = decide(&auth, "/mscv.v1.ReplayService/Insert", Some("actor-t")).unwrap();
        assert_eq!(caller.role, Some(Role::Actor));
        assert!(caller.may_act_as(0) && caller.may_act_as(1));
        assert!(!caller.may_act_as(2));
        let learner = decide(&auth, "/mscv.v1.ReplayService/Stats", Some("learner-t")).unwrap();
        assert!(!learner.may_act_as(0));
        assert!(Caller::ANYONE.may_act_as(u32::MAX));
    }

    #[test]
    fn a_read_token_closes_the_reads_to_strangers_only() {
        let auth = roles().grant(Role::Reader, cred("read-t"));
        let act = "/mscv.v1.PolicyService/Act";
        assert!(decide(&auth, act, Some("read-t")).is_ok());
        assert!(decide(&auth, act, Some("learner-t")).is_ok());
        assert!(decide(&auth, act, Some("actor-t")).is_ok());
        let e = decide(&auth, act, None).unwrap_err().into_status();
        assert_eq!(e.code(), tonic::Code::Unauthenticated);
        assert!(decide(&auth, act, Some("stranger")).is_err());
        // a reader cannot write
        assert!(decide(&auth, "/mscv.v1.ReplayService/GetBatch", Some("read-t")).is_err());
        // health stays open for probes
        assert!(decide(&auth, "/grpc.health.v1.Health/Check", None).is_ok());
    }

    #[test]
    fn an_unknown_rpc_of_the_schema_is_refused_and_extra_paths_are_guarded() {
        let auth = roles().protect("/x.Y/Z", &[Role::Learner]);
        assert!(decide(&auth, "/mscv.v1.ReplayService/Drop", Some("learner-t")).is_err());
        assert!(decide(&auth, "/x.Y/Z", Some("learner-t")).is_ok());
        assert!(decide(&auth, "/x.Y/Z", Some("actor-t")).is_err());
        assert!(auth.is_protected("/mscv.v1.ReplayService/GetBatch"));
        assert!(!auth.is_protected("/mscv.v1.PolicyService/Act"));
    }

    #[test]
    fn a_digest_checks_the_token_it_was_made_from() {
        let c = cred("s3cret");
        let text = c.digest_text();
        assert!(text.starts_with("sha256:") && text.len() == 7 + 64);
        assert!(!text.contains("s3cret"));
        assert_eq!(Credential::parse(&text).unwrap(), c);
        assert_eq!(Credential::parse("s3cret").unwrap(), c);
        assert!(Credential::parse("sha256:abc").is_err());
        assert!(Credential::parse(&format!("sha256:{}", "g".repeat(64))).is_err());
        let auth = Auth::roles().grant(Role::Learner, Credential::parse(&text).unwrap());
        assert!(decide(&auth, "/mscv.v1.ReplayService/GetBatch", Some("s3cret")).is_ok());
    }

    #[test]
    fn actor_id_ranges_parse_and_print() {
        for (text, lo, hi) in [
            ("*", 0, u32::MAX),
            ("7", 7, 7),
            ("0-7", 0, 7),
            (" 3 - 4 ", 3, 4),
        ] {
            let ids: ActorIds = text.parse().unwrap();
            assert_eq!((ids.lo, ids.hi), (lo, hi), "{text}");
            assert_eq!(ids.to_string().parse::<ActorIds>().unwrap(), ids);
        }
        for bad in ["", "a", "5-2", "-1", "0-", "4294967296"] {
            assert!(bad.parse::<ActorIds>().is_err(), "{bad}");
        }
    }

    #[test]
    fn tokens_that_cannot_travel_in_a_header_are_refused() {
        assert!(matches!(Auth::with_token(""), Err(Error::BadToken(_))));
        assert!(matches!(Auth::with_token("a b"), Err(Error::BadToken(_))));
        assert!(matches!(Auth::with_token("é"), Err(Error::BadToken(_))));
        assert!(!Auth::new(None).unwrap().is_enabled());
    }

    #[test]
    fn debug_never_prints_a_token() {
        let auth = Auth::with_token("s3cret").unwrap();
        assert!(!format!("{auth:?}").contains("s3cret"));
        assert!(!format!("{:?}", cred("s3cret")).contains("s3cret"));
    }
}
