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
/// with `method` (Unspecified: the server's default) and the planes to intercept.
pub fn predict_request(
    recording: &Recording,
    ball: &str,
    observe: Option<usize>,
    method: v1::Method,
    intercepts: &[v1::InterceptPlane],
    surface_kind: Option<&str>,
) -> Result<v1::PredictRequest, OneShotError> {
    let n = match observe {
        Some(0) => return Err(OneShotError::NothingToSend),
        Some(n) => n.min(recording.points.len()),
        None => recording.points.len(),
    };
    Ok(v1::PredictRequest {
        ball_type: ball.to_owned(),
        points: recording.points[..n].iter().map(to_wire).collect(),
        options: (method != v1::Method::Unspecified
            || !intercepts.is_empty()
            || surface_kind.is_some())
        .then(|| v1::PredictionOptions {
            method: method as i32,
            intercepts: intercepts.to_vec(),
            surface_kind: surface_kind.unwrap_or_default().to_owned(),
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
    intercepts: &[v1::InterceptPlane],
    surface_kind: Option<&str>,
) -> Result<OneShot, OneShotError> {
    let request = predict_request(recording, ball, observe, method, intercepts, surface_kind)?;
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

/// A plane to intercept as `balltraj predict --intercept` writes it: `X,Y,Z,NX,NY,NZ` (a point on
/// the plane and its normal, world frame, metres), then optionally `before`, `after` or `any` (the
/// phase: before the first bounce, after it, or the first crossing wherever it is; the default) and
/// `either` (count crossings both ways; by default only the ball moving along the normal). For
/// example `0,0,0.25,0,0,1,after` is the rise through 0.25 m after the bounce, `1.37,0,0,1,0,0`
/// the plane x = 1.37 m crossed towards +x.
pub fn parse_intercept(spec: &str) -> Result<v1::InterceptPlane, String> {
    let parts: Vec<&str> = spec.split(',').map(str::trim).collect();
    if parts.len() < 6 {
        return Err(format!(
            "`{spec}`: an intercept plane is X,Y,Z,NX,NY,NZ[,before|after|any][,either]"
        ));
    }
    let mut v = [0.0; 6];
    for (slot, text) in v.iter_mut().zip(&parts) {
        *slot = text
            .parse::<f64>()
            .ok()
            .filter(|x| x.is_finite())
            .ok_or_else(|| format!("`{spec}`: `{text}` is not a finite number"))?;
    }
    let mut plane = v1::InterceptPlane {
        point: Some(v1::Vector3 {
            x: v[0],
            y: v[1],
            z: v[2],
        }),
        normal: Some(v1::Vector3 {
            x: v[3],
            y: v[4],
            z: v[5],
        }),
        ..Default::default()
    };
    if v[3] == 0.0 && v[4] == 0.0 && v[5] == 0.0 {
        return Err(format!("`{spec}`: the normal has no direction"));
    }
    for word in &parts[6..] {
        match *word {
            "before" => plane.phase = v1::InterceptPhase::BeforeBounce as i32,
            "after" => plane.phase = v1::InterceptPhase::AfterBounce as i32,
            "any" => plane.phase = v1::InterceptPhase::Any as i32,
            "either" => plane.either_way = true,
            other => {
                return Err(format!(
                    "`{spec}`: `{other}` is none of before, after, any, either"
                ));
            }
        }
    }
    Ok(plane)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intercept_specs_parse_and_bad_ones_are_named() {
        let p = parse_intercept("0, 0, 0.25, 0, 0, 1, after").unwrap();
        assert_eq!(p.point.unwrap().z, 0.25);
        assert_eq!(p.normal.unwrap().z, 1.0);
        assert_eq!(p.phase, v1::InterceptPhase::AfterBounce as i32);
        assert!(!p.either_way);
        let p = parse_intercept("-1.37,0,0,-1,0,0,either,before").unwrap();
        assert_eq!(p.point.unwrap().x, -1.37);
        assert!(p.either_way);
        assert_eq!(p.phase, v1::InterceptPhase::BeforeBounce as i32);
        for (bad, says) in [
            ("0,0,1", "X,Y,Z,NX,NY,NZ"),
            ("0,0,1,0,0,x", "`x` is not a finite number"),
            ("0,0,1,0,0,inf", "`inf` is not a finite number"),
            ("0,0,1,0,0,0", "no direction"),
            ("0,0,1,0,0,1,later", "`later` is none of"),
        ] {
            let e = parse_intercept(bad).unwrap_err();
            assert!(e.contains(says), "{bad}: {e}");
        }
    }
}
