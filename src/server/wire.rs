//! The JSON the API speaks: what clients send (settings) and what they get (jobs, dry runs, health).
//! `api/openapi.yaml` describes exactly these shapes; a test checks responses against it.

use super::job::{JobRecord, SceneSummary};
use crate::output::{Exposure, Format, ToneMap};
use crate::settings::{Caps, Kind, Settings, SettingsError};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::time::{Duration, SystemTime};

/// The settings a submission gives, as `name=value` pairs in the order given: the multipart
/// `settings` part's fields first, then the query parameters, so that a query parameter wins.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GivenSettings(pub Vec<(String, String)>);

impl GivenSettings {
    /// The pairs of a query string (percent-decoded).
    pub fn from_query(query: &str) -> Result<GivenSettings, SettingsError> {
        serde_urlencoded::from_str::<Vec<(String, String)>>(query)
            .map(GivenSettings)
            .map_err(|e| SettingsError { name: "query", reason: format!("the query string is malformed: {e}") })
    }

    /// The pairs of a JSON object of settings (the multipart `settings` part).
    pub fn from_json(bytes: &[u8]) -> Result<GivenSettings, String> {
        let object: serde_json::Map<String, serde_json::Value> =
            serde_json::from_slice(bytes).map_err(|e| format!("not a JSON object: {e}"))?;
        let pairs = Settings::json_pairs(&object)?;
        Ok(GivenSettings(pairs.into_iter().map(|(k, v)| (k.to_owned(), v)).collect()))
    }

    /// `self`'s pairs, then `later`'s (which win).
    pub fn then(mut self, later: GivenSettings) -> GivenSettings {
        self.0.extend(later.0);
        self
    }

    /// The settings given, over the CLI's defaults; the reason when a name is unknown or a value
    /// does not parse.
    pub fn parse(&self) -> Result<Settings, String> {
        Settings::from_pairs(self.0.iter().map(|(k, v)| (k.as_str(), v.clone())))
    }
}

/// The settings in force: `s` with the server's solve limit as its time limit when it has none
/// (a limit the job did not ask for: its mesh is the default one, not one planned for that time),
/// defaults beyond the server's caps at the caps, validated against them.
pub fn within_limits(mut s: Settings, caps: &Caps, max_solve: Duration) -> Result<Settings, SettingsError> {
    let max_secs = max_solve.as_secs_f64();
    match s.time_limit {
        None => {
            s.elements = s.elements.or(Some(crate::settings::DEFAULT_ELEMENTS.min(caps.max_elements)));
            s.time_limit = Some(max_secs);
        }
        Some(t) if t > max_secs => {
            return Err(SettingsError {
                name: "time_limit",
                reason: format!("{t} s exceeds the server's limit of {max_secs} s"),
            })
        }
        Some(_) => {}
    }
    let s = s.defaults_within(caps);
    s.validate(caps)?;
    Ok(s)
}

/// `GET /v1/settings`: what a job may set on this server, as a JSON Schema object in the vocabulary
/// of `api/openapi.yaml`'s `SettingsInput`, read off [`Settings::describe`] under this server's caps,
/// with its solve limit as `time_limit`'s maximum and default (what [`within_limits`] applies).
/// Properties are in declaration order, which is the order a form shows them in.
#[derive(Debug, Serialize)]
pub struct SettingsSchema {
    #[serde(rename = "type")]
    pub kind: &'static str,
    pub description: &'static str,
    #[serde(serialize_with = "in_order")]
    pub properties: Vec<(String, serde_json::Value)>,
    #[serde(rename = "additionalProperties")]
    pub additional_properties: bool,
}

fn in_order<S: serde::Serializer>(props: &[(String, serde_json::Value)], s: S) -> Result<S::Ok, S::Error> {
    s.collect_map(props.iter().map(|(k, v)| (k, v)))
}

/// A bound as JSON: an integer setting's as an integer (`u64::MAX` exactly, not as a float).
fn bound_value(v: f64, integer: bool) -> serde_json::Value {
    if integer && v >= 0.0 && v.fract() == 0.0 {
        serde_json::Value::from(v as u64)
    } else {
        serde_json::Value::from(v)
    }
}

impl SettingsSchema {
    pub fn of(caps: &Caps, max_solve: Duration) -> SettingsSchema {
        use serde_json::Value;
        let max_secs = max_solve.as_secs_f64();
        let properties = Settings::describe(caps)
            .into_iter()
            .map(|d| {
                let mut p = serde_json::Map::new();
                let ty = match &d.kind {
                    Kind::Flag => "boolean",
                    Kind::Integer => "integer",
                    Kind::Number => "number",
                    Kind::Choice(_) | Kind::Text => "string",
                };
                p.insert("type".into(), ty.into());
                if let Kind::Choice(names) = &d.kind {
                    p.insert("enum".into(), names.clone().into());
                }
                if let Some(b) = d.bounds {
                    let integer = d.kind == Kind::Integer;
                    let (lo, hi) =
                        if b.exclusive { ("exclusiveMinimum", "exclusiveMaximum") } else { ("minimum", "maximum") };
                    p.insert(lo.into(), bound_value(b.min, integer));
                    p.insert(hi.into(), bound_value(b.max, integer));
                    if let Some(m) = b.multiple_of {
                        p.insert("multipleOf".into(), m.into());
                    }
                }
                let mut default = d.default;
                if d.name == "time_limit" {
                    p.remove("exclusiveMaximum");
                    p.insert("maximum".into(), max_secs.into());
                    default = max_secs.into();
                }
                if !default.is_null() {
                    p.insert("default".into(), default);
                }
                p.insert("description".into(), d.help.into());
                (d.name, Value::Object(p))
            })
            .collect();
        SettingsSchema {
            kind: "object",
            description:
                "The settings a job may give (query parameters of POST /v1/jobs, or its multipart settings part), \
                          with this server's limits; a setting left out takes its default.",
            properties,
            additional_properties: false,
        }
    }
}

/// Query parameters of an image download: a new view of the job's latest state.
#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageQuery {
    pub width: Option<usize>,
    pub height: Option<usize>,
    pub exposure: Option<Exposure>,
    pub tonemap: Option<ToneMap>,
}

/// Query parameters of `GET /v1/jobs`.
#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ListQuery {
    pub state: Option<String>,
    pub limit: Option<usize>,
}

/// A point in time as RFC 3339 UTC with milliseconds, e.g. `2026-12-12T11:39:09.123Z`.
pub fn rfc3339(t: SystemTime) -> String {
    humantime::format_rfc3339_millis(t).to_string()
}

#[derive(Debug, Serialize)]
pub struct SceneView {
    pub file: String,
    pub triangles: usize,
    pub elements: usize,
    pub patches: usize,
    pub emitters: usize,
    pub cameras: usize,
    pub width: usize,
    pub height: usize,
    pub warnings: Vec<String>,
}

impl SceneView {
    pub fn of(s: &SceneSummary) -> Self {
        SceneView {
            file: s.file.clone(),
            triangles: s.triangles,
            elements: s.elements,
            patches: s.patches,
            emitters: s.emitters,
            cameras: s.cameras,
            width: s.width,
            height: s.height,
            warnings: s.warnings.clone(),
        }
    }
}

#[derive(Debug, Serialize)]
pub struct ProgressView {
    pub shots: u64,
    /// Unshot / emitted power.
    pub unshot_fraction: f64,
    /// Seconds of solving so far.
    pub elapsed_seconds: f64,
    pub elements: usize,
    /// Version of the latest snapshot (0: none yet); images carry it in their ETag.
    pub snapshot: u64,
}

impl ProgressView {
    pub fn of(r: &JobRecord) -> Self {
        ProgressView {
            shots: r.progress.shots,
            unshot_fraction: r.progress.unshot_fraction,
            elapsed_seconds: r.progress.elapsed.as_secs_f64(),
            elements: r.progress.elements,
            snapshot: r.snapshot,
        }
    }
}

#[derive(Debug, Serialize)]
pub struct Links {
    #[serde(rename = "self")]
    pub this: String,
    /// One per output format, under the format's link name (`image_png`, `report`, …).
    #[serde(flatten)]
    pub outputs: BTreeMap<&'static str, String>,
    pub events: String,
    pub cancel: String,
}

#[derive(Debug, Serialize)]
pub struct JobView {
    pub id: String,
    pub state: &'static str,
    pub created_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
    /// When the results will be deleted (set once the job finishes).
    pub expires_at: Option<String>,
    /// How long results stay after the job finishes, seconds.
    pub retention_seconds: u64,
    pub progress: ProgressView,
    /// Why the solve ended: converged, max_shots, time_limit, cancelled.
    pub stop_reason: Option<&'static str>,
    /// Why the job failed or was cancelled.
    pub reason: Option<String>,
    pub settings: Settings,
    pub scene: SceneView,
    pub links: Links,
    pub request_id: Option<String>,
}

/// Where a job lives.
pub fn job_path(id: &impl std::fmt::Display) -> String {
    format!("/v1/jobs/{id}")
}

impl JobView {
    pub fn of(r: &JobRecord) -> Self {
        let base = job_path(&r.id);
        JobView {
            id: r.id.to_string(),
            state: r.state.as_str(),
            created_at: rfc3339(r.created),
            started_at: r.started.map(rfc3339),
            finished_at: r.finished.map(rfc3339),
            expires_at: r.expires.map(rfc3339),
            retention_seconds: r.retention.as_secs(),
            progress: ProgressView::of(r),
            stop_reason: r.stop.map(|s| s.as_str()),
            reason: r.reason.clone(),
            settings: r.settings.clone(),
            scene: SceneView::of(&r.scene),
            links: Links {
                outputs: Format::ALL.iter().map(|f| (f.spec().link, format!("{base}/{}", f.file_name()))).collect(),
                events: format!("{base}/events"),
                cancel: format!("{base}/cancel"),
                this: base,
            },
            request_id: r.request_id.clone(),
        }
    }
}

#[derive(Debug, Serialize)]
pub struct JobList {
    pub jobs: Vec<JobView>,
}

/// The answer to `?dry_run=true`: the scene would be accepted with these settings.
#[derive(Debug, Serialize)]
pub struct DryRunView {
    pub valid: bool,
    pub scene: SceneView,
    pub settings: Settings,
}

#[derive(Debug, Serialize)]
pub struct Health {
    pub status: &'static str,
}

#[derive(Debug, Serialize)]
pub struct Readiness {
    pub status: &'static str,
    pub queued: usize,
    pub queue_capacity: usize,
    pub running: usize,
    pub workers: usize,
}

#[cfg(test)]
mod tests {
    use super::*;

    use std::time::UNIX_EPOCH;

    #[test]
    fn rfc3339_matches_known_instants() {
        assert_eq!(rfc3339(UNIX_EPOCH), "1970-01-01T00:00:00.000Z");
        // 2000-02-29 (a leap day) 12:34:56.789 UTC.
        let t = UNIX_EPOCH + Duration::from_millis(951_827_696_789);
        assert_eq!(rfc3339(t), "2000-02-29T12:34:56.789Z");
        let t = UNIX_EPOCH + Duration::from_secs(1_798_675_200);
        assert_eq!(rfc3339(t), "2026-12-31T00:00:00.000Z");
    }

    #[test]
    fn settings_resolve_with_defaults_caps_and_time_limit() {
        let caps = Caps::default();
        let max = Duration::from_secs(60);
        let given = |q: &str| GivenSettings::from_query(q).unwrap();
        let resolve = |g: GivenSettings| within_limits(g.parse().unwrap(), &caps, max);
        let s = resolve(given("")).unwrap();
        assert_eq!(s.time_limit, Some(60.0));
        assert_eq!(s.elements, Some(crate::settings::DEFAULT_ELEMENTS), "the server's limit is a cut, not a plan");
        assert_eq!(resolve(given("time_limit=5")).unwrap().elements, None, "left to the plan");
        assert_eq!(resolve(given("time_limit=5&elements=900")).unwrap().elements, Some(900));
        assert_eq!(resolve(given("time_limit=61")).unwrap_err().name, "time_limit");
        // Defaults beyond a server's caps come down to them; values given are refused.
        let small = Caps { max_elements: 700, max_hemicube: 41, ..Caps::default() };
        let s = within_limits(given("").parse().unwrap(), &small, max).unwrap();
        assert_eq!((s.elements, s.hemicube), (Some(700), Some(40)));
        let e = within_limits(given("elements=701").parse().unwrap(), &small, max).unwrap_err();
        assert_eq!(e.name, "elements");
        assert_eq!(resolve(given("hemicube=33")).unwrap_err().name, "hemicube");
        assert_eq!(resolve(given("weak_shot=3")).unwrap_err().name, "weak_shot");
        let part = GivenSettings::from_json(br#"{"width": 10, "height": 20, "form_factors": "raycast"}"#).unwrap();
        let m = resolve(part.then(given("width=30"))).unwrap();
        assert_eq!((m.width, m.height, m.form_factors), (Some(30), Some(20), crate::formfactor::FormFactors::Raycast));
        assert!(given("colour=red").parse().unwrap_err().contains("colour"));
        assert!(GivenSettings::from_json(b"[1]").is_err());
    }

    #[test]
    fn exposure_reads_auto_numbers_and_numeric_strings() {
        let v: Exposure = serde_json::from_str("\"auto\"").unwrap();
        assert_eq!(v, Exposure::Auto);
        let v: Exposure = serde_json::from_str("-1.5").unwrap();
        assert_eq!(v, Exposure::Ev(-1.5));
        let v: Exposure = serde_json::from_str("\"2\"").unwrap();
        assert_eq!(v, Exposure::Ev(2.0));
        assert!(serde_json::from_str::<Exposure>("\"bright\"").is_err());
    }
}
