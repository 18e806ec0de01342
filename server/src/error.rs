//! The one place where the server's errors become wire errors: inline `PointError` codes for the
//! Track stream, and `tonic::Status` for stream-level and unary failures.
use balltraj_proto::v1::{self, ErrorCode};
use tonic::Status;

use crate::registry::RegistryError;
use crate::session::SessionError;

impl SessionError {
    /// The inline error code of this error.
    pub fn code(&self) -> ErrorCode {
        match self {
            SessionError::NonFinite { .. } => ErrorCode::NonFinite,
            SessionError::TimeNotIncreasing { .. } => ErrorCode::TimeNotIncreasing,
            SessionError::Unknown(_) => ErrorCode::UnknownBallType,
            SessionError::MissingBallType { .. } => ErrorCode::MissingBallType,
            SessionError::Ended { .. } => ErrorCode::TrajectoryEnded,
            SessionError::Expired { .. } => ErrorCode::TrajectoryExpired,
            SessionError::SessionsPerCourt { .. }
            | SessionError::SessionsInAll { .. }
            | SessionError::PointsPerTrajectory { .. } => ErrorCode::LimitExceeded,
            SessionError::InvalidArgument(_) => ErrorCode::InvalidArgument,
            SessionError::PredictionFailed(_) => ErrorCode::PredictionFailed,
        }
    }
}

impl From<&SessionError> for v1::PointError {
    fn from(e: &SessionError) -> Self {
        v1::PointError {
            code: e.code() as i32,
            message: e.to_string(),
        }
    }
}

impl From<RegistryError> for Status {
    fn from(e: RegistryError) -> Self {
        match e {
            RegistryError::UnknownBallType { .. } | RegistryError::UnknownVersion { .. } => {
                Status::not_found(e.to_string())
            }
            RegistryError::Unreadable { .. } | RegistryError::NoValidModel { .. } => {
                Status::failed_precondition(e.to_string())
            }
        }
    }
}

/// For the unary Predict call, where a bad request fails the call.
impl From<SessionError> for Status {
    fn from(e: SessionError) -> Self {
        match e {
            SessionError::Unknown(inner) => inner.into(),
            SessionError::SessionsPerCourt { .. }
            | SessionError::SessionsInAll { .. }
            | SessionError::PointsPerTrajectory { .. } => Status::resource_exhausted(e.to_string()),
            // The input is usable as a request but not as a flight.
            SessionError::PredictionFailed(_) => Status::failed_precondition(e.to_string()),
            _ => Status::invalid_argument(e.to_string()),
        }
    }
}

/// Stream-level errors of the Track service.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ServiceError {
    #[error("the server already has {limit} Track streams open (--max-streams)")]
    TooManyStreams { limit: usize },
    #[error("server shutting down")]
    ShuttingDown,
    #[error("reload failed: {0}")]
    Reload(RegistryError),
    #[error("internal: {0}")]
    Internal(String),
}

impl From<ServiceError> for Status {
    fn from(e: ServiceError) -> Self {
        match e {
            ServiceError::TooManyStreams { .. } => Status::resource_exhausted(e.to_string()),
            ServiceError::ShuttingDown => Status::unavailable(e.to_string()),
            ServiceError::Reload(_) => Status::failed_precondition(e.to_string()),
            ServiceError::Internal(_) => Status::internal(e.to_string()),
        }
    }
}
