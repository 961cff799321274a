//! Connecting to a Scout server, with an optional bearer token on every call.

use anyhow::Context;
use scout_proto::v1::scout_service_client::ScoutServiceClient;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Channel, Endpoint};

/// Adds `authorization: Bearer <token>` to every request when a token is set.
#[derive(Clone, Default)]
pub struct BearerToken(Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>);

impl BearerToken {
    /// A token interceptor; `None` sends no credentials.
    pub fn new(token: Option<&str>) -> anyhow::Result<Self> {
        let value =
            token.map(|t| format!("Bearer {t}").parse().context("the token must be printable ASCII")).transpose()?;
        Ok(Self(value))
    }
}

impl tonic::service::Interceptor for BearerToken {
    fn call(&mut self, mut request: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(value) = &self.0 {
            request.metadata_mut().insert("authorization", value.clone());
        }
        Ok(request)
    }
}

/// The client type every command uses.
pub type ScoutClient = ScoutServiceClient<InterceptedService<Channel, BearerToken>>;

/// Largest message the client accepts or sends (matches the server's default frame limit).
pub const MAX_MESSAGE_BYTES: usize = 64 * 1024 * 1024;

/// Connects to `url` (e.g. `http://127.0.0.1:50051`).
pub async fn connect(url: &str, token: Option<&str>) -> anyhow::Result<ScoutClient> {
    let endpoint = Endpoint::from_shared(url.to_string())
        .with_context(|| format!("{url:?} is not a server URL like http://127.0.0.1:50051"))?;
    let channel =
        endpoint.connect().await.with_context(|| format!("cannot connect to {url}: is scout-server running there?"))?;
    Ok(ScoutServiceClient::with_interceptor(channel, BearerToken::new(token)?)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES))
}
