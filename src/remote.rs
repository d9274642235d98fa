//! The shared remote cache: a second tier behind the local cache, on S3 (or any
//! S3-compatible server) or on a folder that several machines see.
//!
//! It holds the local cache's layout under its prefix: `artifacts/ab/<hash>.arrow`,
//! `stages/ab/<key>.json` and `runs/<pipeline>-<file>/<variant>.json`. Artifacts and
//! manifests are uploaded create-if-absent, artifacts first and the manifest last, so a
//! manifest on the remote always names artifacts that are there, and two machines that
//! compute the same stage cannot overwrite each other: the first upload wins and the second
//! is the same bytes anyway. Nothing read from the remote is trusted: an artifact must hash
//! to its name before it is stored locally, and a manifest must name only content hashes.
//!
//! Credentials and endpoints are read the usual way of S3 clients (`AWS_ACCESS_KEY_ID`,
//! `AWS_SECRET_ACCESS_KEY`, `AWS_REGION`, `AWS_ENDPOINT` for S3-compatible servers,
//! `AWS_ALLOW_HTTP=true` for a server without TLS), through the `object_store` crate.

use std::sync::{Arc, OnceLock};
use std::time::{Duration, SystemTime};

use futures_util::TryStreamExt;

use object_store::aws::{AmazonS3Builder, AmazonS3ConfigKey};
use object_store::local::LocalFileSystem;
use object_store::path::Path as StorePath;
use object_store::{
    BackoffConfig, ClientConfigKey, ObjectStore, ObjectStoreExt, PutMode, PutOptions, PutPayload,
    RetryConfig,
};

use crate::cache::CacheError;
use crate::store::{Listed, Store};

/// A remote cache, opened from a URL: `s3://bucket/prefix`, or a folder (`file:///path` or a
/// plain path). Its client is built on first use, so a run that finds everything in the
/// local cache pays nothing for it.
pub struct Remote {
    url: String,
    kind: Kind,
    client: OnceLock<Result<Client, String>>,
}

enum Kind {
    S3 { bucket: String, prefix: String },
    Folder(std::path::PathBuf),
}

struct Client {
    store: Arc<dyn ObjectStore>,
    prefix: String,
    /// object_store is async; the engine's threads call it through this runtime.
    runtime: tokio::runtime::Runtime,
}

#[derive(Debug, thiserror::Error)]
#[error("remote cache {url}: {message}")]
pub struct RemoteError {
    pub url: String,
    pub message: String,
}

impl Remote {
    /// The remote at `url`; nothing is contacted yet (the first request does).
    pub fn open(url: &str) -> Result<Remote, RemoteError> {
        let kind = if url.trim().is_empty() {
            return Err(RemoteError {
                url: url.to_string(),
                message: "is empty: give s3://BUCKET/PREFIX or a folder".into(),
            });
        } else if let Some(rest) = url.strip_prefix("s3://") {
            let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
            if bucket.is_empty() {
                return Err(RemoteError {
                    url: url.to_string(),
                    message: "names no bucket: write it as s3://BUCKET/PREFIX".into(),
                });
            }
            Kind::S3 {
                bucket: bucket.to_string(),
                prefix: prefix.trim_matches('/').to_string(),
            }
        } else if url.contains("://") && !url.starts_with("file://") {
            return Err(RemoteError {
                url: url.to_string(),
                message: "is neither s3://BUCKET/PREFIX nor a folder (file:///PATH or a path)"
                    .into(),
            });
        } else {
            Kind::Folder(url.strip_prefix("file://").unwrap_or(url).into())
        };
        Ok(Remote {
            url: url.to_string(),
            kind,
            client: OnceLock::new(),
        })
    }

    fn client(&self) -> Result<&Client, RemoteError> {
        self.client
            .get_or_init(|| self.connect())
            .as_ref()
            .map_err(|message| RemoteError {
                url: self.url.clone(),
                message: message.clone(),
            })
    }

    fn connect(&self) -> Result<Client, String> {
        // Stage threads may call it at once: a current-thread runtime lets them, one
        // driving the sockets for all.
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| format!("cannot start its client: {e}"))?;
        let (store, prefix): (Arc<dyn ObjectStore>, String) = match &self.kind {
            Kind::S3 { bucket, prefix } => {
                // A server that has gone away should fail a run in seconds, not in the
                // minutes of object_store's default retries.
                let retry = RetryConfig {
                    backoff: BackoffConfig {
                        init_backoff: Duration::from_millis(100),
                        max_backoff: Duration::from_secs(2),
                        base: 2.0,
                    },
                    max_retries: 3,
                    retry_timeout: Duration::from_secs(20),
                };
                let store = AmazonS3Builder::from_env()
                    .with_bucket_name(bucket)
                    .with_retry(retry)
                    .with_config(
                        AmazonS3ConfigKey::Client(ClientConfigKey::ConnectTimeout),
                        "5s",
                    )
                    .with_config(AmazonS3ConfigKey::Client(ClientConfigKey::Timeout), "60s")
                    .build()
                    .map_err(|e| e.to_string())?;
                (Arc::new(store), prefix.clone())
            }
            Kind::Folder(folder) => {
                std::fs::create_dir_all(folder)
                    .map_err(|e| format!("cannot create the folder: {e}"))?;
                let folder = folder
                    .canonicalize()
                    .map_err(|e| format!("cannot open the folder: {e}"))?;
                let store = LocalFileSystem::new_with_prefix(&folder).map_err(|e| e.to_string())?;
                (Arc::new(store), String::new())
            }
        };
        Ok(Client {
            store,
            prefix,
            runtime,
        })
    }

    /// The client, and where object `name` is in its store.
    fn at(&self, name: &str) -> Result<(&Client, StorePath), RemoteError> {
        let client = self.client()?;
        let path = if client.prefix.is_empty() {
            StorePath::from(name)
        } else {
            StorePath::from(format!("{}/{name}", client.prefix))
        };
        Ok((client, path))
    }

    fn error(&self, what: &str, name: &str, e: impl std::fmt::Display) -> RemoteError {
        RemoteError {
            url: self.url.clone(),
            message: format!("{what} {name}: {e}"),
        }
    }
}

/// Uploads are create-if-absent where the cache asks for it (artifacts, manifests) and
/// replace only run records.
impl Store for Remote {
    fn location(&self) -> &str {
        &self.url
    }

    fn get(&self, name: &str) -> Result<Option<Vec<u8>>, CacheError> {
        let (client, path) = self.at(name)?;
        client
            .runtime
            .block_on(async {
                match client.store.get(&path).await {
                    Ok(got) => match got.bytes().await {
                        Ok(bytes) => Ok(Some(bytes.to_vec())),
                        Err(e) => Err(self.error("reading", name, e)),
                    },
                    Err(object_store::Error::NotFound { .. }) => Ok(None),
                    Err(e) => Err(self.error("reading", name, e)),
                }
            })
            .map_err(CacheError::from)
    }

    fn size(&self, name: &str) -> Result<Option<u64>, CacheError> {
        let (client, path) = self.at(name)?;
        client
            .runtime
            .block_on(async {
                match client.store.head(&path).await {
                    Ok(meta) => Ok(Some(meta.size)),
                    Err(object_store::Error::NotFound { .. }) => Ok(None),
                    Err(e) => Err(self.error("looking up", name, e)),
                }
            })
            .map_err(CacheError::from)
    }

    fn put_if_absent(&self, name: &str, bytes: &[u8]) -> Result<bool, CacheError> {
        let (client, path) = self.at(name)?;
        let options = PutOptions {
            mode: PutMode::Create,
            ..PutOptions::default()
        };
        client
            .runtime
            .block_on(async {
                match client
                    .store
                    .put_opts(&path, PutPayload::from(bytes.to_vec()), options)
                    .await
                {
                    Ok(_) => Ok(true),
                    Err(object_store::Error::AlreadyExists { .. })
                    | Err(object_store::Error::Precondition { .. }) => Ok(false),
                    Err(e) => Err(self.error("uploading", name, e)),
                }
            })
            .map_err(CacheError::from)
    }

    fn put(&self, name: &str, bytes: &[u8]) -> Result<(), CacheError> {
        let (client, path) = self.at(name)?;
        client
            .runtime
            .block_on(async {
                client
                    .store
                    .put(&path, PutPayload::from(bytes.to_vec()))
                    .await
                    .map(|_| ())
                    .map_err(|e| self.error("uploading", name, e))
            })
            .map_err(CacheError::from)
    }

    fn delete(&self, name: &str) -> Result<(), CacheError> {
        let (client, path) = self.at(name)?;
        client
            .runtime
            .block_on(async {
                match client.store.delete(&path).await {
                    Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
                    Err(e) => Err(self.error("deleting", name, e)),
                }
            })
            .map_err(CacheError::from)
    }

    fn list(&self, dir: &str) -> Result<Vec<Listed>, CacheError> {
        let (client, path) = self.at(dir)?;
        let skip = if client.prefix.is_empty() {
            0
        } else {
            client.prefix.len() + 1
        };
        client
            .runtime
            .block_on(async {
                let metas: Vec<_> = client
                    .store
                    .list(Some(&path))
                    .try_collect()
                    .await
                    .map_err(|e| self.error("listing", dir, e))?;
                let mut listed: Vec<Listed> = metas
                    .into_iter()
                    .map(|m| Listed {
                        name: m.location.as_ref()[skip.min(m.location.as_ref().len())..]
                            .to_string(),
                        bytes: m.size,
                        modified: SystemTime::UNIX_EPOCH
                            + Duration::from_secs(m.last_modified.timestamp().max(0) as u64),
                    })
                    .collect();
                listed.sort_by(|a, b| a.name.cmp(&b.name));
                Ok::<_, RemoteError>(listed)
            })
            .map_err(CacheError::from)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_that_are_not_remotes_are_refused() {
        for url in ["s3://", "http://example.com/x", " "] {
            let e = Remote::open(url).err().expect(url);
            assert!(e.to_string().contains(url), "{e}");
        }
    }
}
