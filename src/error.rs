use thiserror::Error;

/// Everything that can go wrong, with a message fit for an end user.
#[derive(Debug, Error)]
pub enum Error {
    #[error("cannot read {path}: {message}")]
    Io { path: String, message: String },
    #[error("cannot write {path}: {message}")]
    Write { path: String, message: String },
    #[error("{path}: {message}")]
    File { path: String, message: String },
    #[error("not a supported image: {0}")]
    Decode(String),
    #[error("image is {width}x{height} pixels; at least {min}x{min} are needed")]
    ImageTooSmall { width: u32, height: u32, min: u32 },
    #[error("image is {width}x{height} pixels; at most {max} pixels per side are accepted")]
    ImageTooLarge { width: u32, height: u32, max: u32 },
    #[error("image is {width}x{height} pixels ({:.1} MP); at most {:.1} MP are decoded (the max-pixels option)", *width as f64 * *height as f64 / 1e6, *max_pixels as f64 / 1e6)]
    TooManyPixels { width: u32, height: u32, max_pixels: u64 },
    #[error("weights: {0}")]
    Weights(String),
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    #[error("backend: {0}")]
    Backend(String),
    /// A progress callback asked to stop, or failed.
    #[error("stopped: {0}")]
    Stopped(String),
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    /// The same error, naming the file it came from.
    pub fn in_file(self, path: &std::path::Path) -> Self {
        match self {
            Self::Io { .. } => self,
            other => Self::File { path: path.display().to_string(), message: other.to_string() },
        }
    }

    pub fn write(path: impl AsRef<std::path::Path>, err: std::io::Error) -> Self {
        Self::Write { path: path.as_ref().display().to_string(), message: err.to_string() }
    }

    pub fn io(path: impl AsRef<std::path::Path>, err: std::io::Error) -> Self {
        Self::Io { path: path.as_ref().display().to_string(), message: err.to_string() }
    }
}
