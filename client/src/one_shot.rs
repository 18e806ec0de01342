//! `balltraj predict`: one recording's points (or its first N) in one unary `Predict` call.
use balltraj_proto::v1;

use crate::client::{BalltrajClient, ClientError, to_wire};
use crate::recording::Recording;

/// A `Predict` call's answer for a recording.
#[derive(Debug, Clone)]
pub struct OneShot {
    /// Points sent: the recording's first `observe`, or all.
    pub points_sent: usize,
    /// Time of the last point sent, seconds.
    pub last_t: f64,
    pub response: v1::PredictResponse,
}

/// Why a recording could not be predicted.
#[derive(Debug, thiserror::Error)]
pub enum OneShotError {
    #[error("--observe 0: send at least one point")]
    NothingToSend,
    #[error(transparent)]
    Call(#[from] ClientError),
    #[error("the server answered without a prediction")]
    NoPrediction,
}

/// The request for the first `observe` points of `recording` (all when None), as ball `ball`,
/// with `method` (Unspecified: the server's default).
pub fn predict_request(
    recording: &Recording,
    ball: &str,
    observe: Option<usize>,
    method: v1::Method,
) -> Result<v1::PredictRequest, OneShotError> {
    let n = match observe {
        Some(0) => return Err(OneShotError::NothingToSend),
        Some(n) => n.min(recording.points.len()),
        None => recording.points.len(),
    };
    Ok(v1::PredictRequest {
        ball_type: ball.to_owned(),
        points: recording.points[..n].iter().map(to_wire).collect(),
        options: (method != v1::Method::Unspecified).then(|| v1::PredictionOptions {
            method: method as i32,
            ..Default::default()
        }),
        ..Default::default()
    })
}

/// Sends [`predict_request`] and returns the answer.
pub async fn predict_recording(
    client: &mut BalltrajClient,
    recording: &Recording,
    ball: &str,
    observe: Option<usize>,
    method: v1::Method,
) -> Result<OneShot, OneShotError> {
    let request = predict_request(recording, ball, observe, method)?;
    let points_sent = request.points.len();
    let last_t = request.points.last().map_or(0.0, |p| p.t);
    let response = client.predict(request).await?;
    if response.prediction.is_none() {
        return Err(OneShotError::NoPrediction);
    }
    Ok(OneShot {
        points_sent,
        last_t,
        response,
    })
}
