//! The browser page on the gRPC port: GET and HEAD requests are answered from the built page's
//! directory (`web.dir`), everything else (gRPC and gRPC-Web, which are POST) goes on to the
//! services. One port serves the page and the API it calls, so the page needs no CORS and no
//! second address.

use std::convert::Infallible;
use std::future::Future;
use std::path::{Component, Path, PathBuf};
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};

use http::{HeaderValue, Method, Request, Response, StatusCode, header};
use tonic::body::Body;
use tower::{Layer, Service};

/// Where the page's files are: `dir` from the working directory, else from the source checkout
/// this server was built in (so `cargo run -p scout-server` works from anywhere in a checkout);
/// `None` when `dir` is empty or names no directory with an `index.html`.
pub fn resolve_dir(dir: &str) -> Option<PathBuf> {
    if dir.is_empty() {
        return None;
    }
    let path = Path::new(dir);
    let mut candidates = vec![path.to_path_buf()];
    if path.is_relative() {
        candidates.push(Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(path));
    }
    candidates.into_iter().find(|c| c.join("index.html").is_file())
}

/// The file under `root` that the request path `uri_path` names (`/` is `index.html`), or
/// `None` for a path that leaves `root` or has a component that is not a plain name.
fn file_for(root: &Path, uri_path: &str) -> Option<PathBuf> {
    let relative = uri_path.trim_start_matches('/');
    let relative = if relative.is_empty() || relative.ends_with('/') {
        format!("{relative}index.html")
    } else {
        relative.to_string()
    };
    let relative = Path::new(&relative);
    relative.components().all(|c| matches!(c, Component::Normal(_))).then(|| root.join(relative))
}

/// The `Content-Type` of a page file, by extension.
fn content_type(path: &Path) -> &'static str {
    match path.extension().and_then(|e| e.to_str()) {
        Some("html") => "text/html; charset=utf-8",
        Some("js" | "mjs") => "text/javascript; charset=utf-8",
        Some("css") => "text/css; charset=utf-8",
        Some("json" | "map") => "application/json",
        Some("svg") => "image/svg+xml",
        Some("png") => "image/png",
        Some("ico") => "image/x-icon",
        _ => "application/octet-stream",
    }
}

/// The response to a GET or HEAD of `uri_path` from the page in `root`.
fn page_response(root: &Path, uri_path: &str, head: bool) -> Response<Body> {
    let status = |code: StatusCode| {
        let mut response = Response::new(Body::empty());
        *response.status_mut() = code;
        response
    };
    let Some(path) = file_for(root, uri_path) else {
        return status(StatusCode::NOT_FOUND);
    };
    match std::fs::read(&path) {
        Ok(bytes) => {
            let length = bytes.len();
            let mut response = Response::new(if head { Body::empty() } else { http_body_full(bytes) });
            let headers = response.headers_mut();
            headers.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type(&path)));
            headers.insert(header::CONTENT_LENGTH, HeaderValue::from(length));
            // The page is rebuilt in place; a browser must not keep a stale bundle.
            headers.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
            response
        }
        Err(error) if error.kind() == std::io::ErrorKind::NotFound => status(StatusCode::NOT_FOUND),
        Err(error) => {
            tracing::warn!(%error, path = %path.display(), "web page: cannot read a file");
            status(StatusCode::INTERNAL_SERVER_ERROR)
        }
    }
}

/// A whole body from bytes.
fn http_body_full(bytes: Vec<u8>) -> Body {
    Body::new(axum::body::Body::from(bytes))
}

/// Serves the page from `dir` in front of the gRPC services (`None`: no page, every request
/// goes on).
#[derive(Debug, Clone)]
pub struct PageLayer {
    root: Option<Arc<PathBuf>>,
}

impl PageLayer {
    /// The layer for the page in `dir`, if any.
    pub fn new(dir: Option<&Path>) -> Self {
        Self { root: dir.map(|d| Arc::new(d.to_path_buf())) }
    }
}

impl<S> Layer<S> for PageLayer {
    type Service = PageService<S>;

    fn layer(&self, inner: S) -> Self::Service {
        PageService { inner, root: self.root.clone() }
    }
}

/// See [`PageLayer`].
#[derive(Debug, Clone)]
pub struct PageService<S> {
    inner: S,
    root: Option<Arc<PathBuf>>,
}

impl<S> Service<Request<Body>> for PageService<S>
where
    S: Service<Request<Body>, Response = Response<Body>, Error = Infallible> + Send + 'static,
    S::Future: Send + 'static,
{
    type Response = Response<Body>;
    type Error = Infallible;
    type Future = Pin<Box<dyn Future<Output = Result<Response<Body>, Infallible>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: Request<Body>) -> Self::Future {
        let page = matches!(*request.method(), Method::GET | Method::HEAD);
        match (&self.root, page) {
            (Some(root), true) => {
                let (root, head) = (root.clone(), *request.method() == Method::HEAD);
                let uri_path = request.uri().path().to_string();
                // The files are small; reading them off the async threads keeps streams moving.
                Box::pin(async move {
                    let response = tokio::task::spawn_blocking(move || page_response(&root, &uri_path, head))
                        .await
                        .unwrap_or_else(|_| {
                            let mut response = Response::new(Body::empty());
                            *response.status_mut() = StatusCode::INTERNAL_SERVER_ERROR;
                            response
                        });
                    Ok(response)
                })
            }
            _ => Box::pin(self.inner.call(request)),
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn paths_stay_inside_the_page() {
        let root = Path::new("/srv/page");
        assert_eq!(file_for(root, "/"), Some(root.join("index.html")));
        assert_eq!(file_for(root, "/app.js"), Some(root.join("app.js")));
        assert_eq!(file_for(root, "/assets/"), Some(root.join("assets/index.html")));
        assert_eq!(file_for(root, "/../etc/passwd"), None);
        assert_eq!(file_for(root, "/a/../../b"), None);
        assert_eq!(file_for(root, "/./a"), None);
        assert_eq!(content_type(Path::new("x/app.js")), "text/javascript; charset=utf-8");
    }

    #[test]
    fn a_directory_without_an_index_is_no_page() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(resolve_dir(dir.path().to_str().unwrap()), None);
        std::fs::write(dir.path().join("index.html"), "<!doctype html>").unwrap();
        assert_eq!(resolve_dir(dir.path().to_str().unwrap()).as_deref(), Some(dir.path()));
        assert_eq!(resolve_dir(""), None);
    }
}
