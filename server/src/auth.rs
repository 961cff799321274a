//! Authentication: a bearer token in the `authorization` metadata names the caller's tenant.
//!
//! With auth disabled every caller is the configured default tenant. Sessions are owned by
//! tenants; the session manager treats another tenant's session as not found.

use std::collections::BTreeMap;
use std::sync::Arc;

use tonic::{Request, Status};

use crate::config::AuthConfig;

/// The authenticated caller, stored in request extensions by [`Authenticator`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Tenant(pub String);

/// A tonic interceptor that resolves the caller's tenant.
#[derive(Clone)]
pub struct Authenticator {
    enabled: bool,
    default_tenant: Tenant,
    tenants_by_token: Arc<BTreeMap<String, String>>,
}

impl Authenticator {
    /// Builds the interceptor from the `[auth]` configuration.
    pub fn new(config: &AuthConfig) -> Self {
        Self {
            enabled: config.enabled,
            default_tenant: Tenant(config.default_tenant.clone()),
            tenants_by_token: Arc::new(config.tokens.clone()),
        }
    }

    /// Resolves the tenant of `authorization` metadata (`Bearer <token>`).
    pub fn tenant_for(&self, authorization: Option<&str>) -> Result<Tenant, Status> {
        if !self.enabled {
            return Ok(self.default_tenant.clone());
        }
        let header = authorization.ok_or_else(|| {
            Status::unauthenticated("missing `authorization: Bearer <token>` metadata (auth is enabled on this server)")
        })?;
        let token = header
            .strip_prefix("Bearer ")
            .ok_or_else(|| Status::unauthenticated("authorization metadata must be `Bearer <token>`"))?;
        // Every known token is compared, each in time independent of where it differs, so the
        // answer's timing does not tell a caller how much of a guess was right.
        let token = token.trim().as_bytes();
        let mut tenant = None;
        for (known, owner) in self.tenants_by_token.iter() {
            if constant_time_eq(known.as_bytes(), token) {
                tenant = Some(owner);
            }
        }
        tenant.map(|t| Tenant(t.clone())).ok_or_else(|| Status::unauthenticated("unknown token"))
    }
}

/// Byte equality that looks at every byte of equal-length inputs (lengths are not secret).
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    let difference = a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y));
    std::hint::black_box(difference) == 0
}

impl tonic::service::Interceptor for Authenticator {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        let header = request.metadata().get("authorization").and_then(|v| v.to_str().ok());
        let tenant = self.tenant_for(header)?;
        request.extensions_mut().insert(tenant);
        Ok(request)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn disabled_auth_gives_the_default_tenant() {
        let auth = Authenticator::new(&AuthConfig::default());
        assert_eq!(auth.tenant_for(None).unwrap(), Tenant("default".into()));
    }

    #[test]
    fn tokens_map_to_tenants() {
        let mut config = AuthConfig { enabled: true, ..AuthConfig::default() };
        config.tokens.insert("t0k3n".into(), "acme".into());
        let auth = Authenticator::new(&config);
        assert_eq!(auth.tenant_for(Some("Bearer t0k3n")).unwrap(), Tenant("acme".into()));
        for bad in [None, Some("t0k3n"), Some("Bearer nope"), Some("Bearer t0k3m"), Some("Bearer t0k3nn")] {
            assert_eq!(auth.tenant_for(bad).unwrap_err().code(), tonic::Code::Unauthenticated);
        }
    }

    #[test]
    fn token_comparison_needs_every_byte() {
        assert!(constant_time_eq(b"abc", b"abc"));
        assert!(!constant_time_eq(b"abc", b"abd"));
        assert!(!constant_time_eq(b"abc", b"xbc"));
        assert!(!constant_time_eq(b"abc", b"abcd"));
        assert!(constant_time_eq(b"", b""));
    }
}
