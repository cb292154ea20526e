//! The one declaration of the job settings ([`hemirad::settings::Settings`]) against every place
//! that describes them: `api/openapi.yaml`'s input and output schemas and the submit route's query
//! parameters must list exactly the declared settings, with the declared defaults, the server's
//! default limits and the enum values the CLI accepts.

use crate::server::openapi;
use hemirad::server::Config;
use hemirad::settings::Settings;
use serde_json::Value;

/// The settings' names and defaults, as the stored form and the report write them.
fn declared() -> serde_json::Map<String, Value> {
    match serde_json::to_value(Settings::default()) {
        Ok(Value::Object(m)) => m,
        other => panic!("settings serialize to an object, not {other:?}"),
    }
}

fn names(props: &Value) -> Vec<String> {
    let mut v: Vec<String> = props.as_object().expect("properties").keys().cloned().collect();
    v.sort();
    v
}

/// The CLI's possible values of a flag (`--tonemap`), in order.
fn possible_values(flag: &str) -> Vec<String> {
    use clap::Args;
    let cmd = Settings::augment_args(clap::Command::new("settings"));
    let arg = cmd.get_arguments().find(|a| a.get_id() == flag).unwrap_or_else(|| panic!("no flag {flag}"));
    arg.get_possible_values().iter().map(|p| p.get_name().to_owned()).collect()
}

#[test]
fn the_api_document_describes_the_declared_settings() {
    let doc = openapi();
    let declared = declared();
    let mut expected: Vec<String> = declared.keys().cloned().collect();
    expected.sort();
    let input = &doc["components"]["schemas"]["SettingsInput"]["properties"];
    let output = &doc["components"]["schemas"]["Settings"];
    assert_eq!(names(input), expected, "SettingsInput");
    assert_eq!(names(&output["properties"]), expected, "Settings");
    let mut required: Vec<String> =
        output["required"].as_array().unwrap().iter().map(|v| v.as_str().unwrap().to_owned()).collect();
    required.sort();
    assert_eq!(required, expected, "every setting in force is in a job's settings");

    // Every setting is a query parameter of the submit route, described by the input schema.
    let params = doc["paths"]["/v1/jobs"]["post"]["parameters"].as_array().unwrap();
    for name in &expected {
        let p =
            params.iter().find(|p| p["name"] == name.as_str()).unwrap_or_else(|| panic!("no query parameter {name}"));
        assert_eq!(p["in"], "query");
        assert_eq!(p["schema"]["$ref"], format!("#/components/schemas/SettingsInput/properties/{name}"), "{name}");
    }

    // Defaults, limits and enum values as declared.
    let caps = Config::default().caps;
    for (name, default) in &declared {
        for schema in [&input[name.as_str()], &output["properties"][name.as_str()]] {
            if !default.is_null() {
                assert_eq!(&schema["default"], default, "default of {name}");
            }
            assert!(schema["description"].as_str().is_some_and(|d| !d.is_empty()), "{name} has no description");
        }
    }
    for b in Settings::bounds(&caps) {
        for schema in [&input[b.name], &output["properties"][b.name]] {
            let (lo, hi) = if b.exclusive { ("exclusiveMinimum", "exclusiveMaximum") } else { ("minimum", "maximum") };
            assert_eq!(schema[lo].as_f64(), Some(b.min), "{lo} of {}", b.name);
            assert_eq!(schema[hi].as_f64(), Some(b.max), "{hi} of {}", b.name);
            assert_eq!(schema["multipleOf"].as_u64(), b.multiple_of, "multipleOf of {}", b.name);
        }
    }
    for name in ["tonemap", "form_factors", "bake"] {
        let listed: Vec<String> =
            input[name]["enum"].as_array().unwrap().iter().map(|v| v.as_str().unwrap().to_owned()).collect();
        assert_eq!(listed, possible_values(name), "{name}");
        // A setting without a default is `null` in force until it follows from the scene.
        let mut in_force = input[name]["enum"].as_array().unwrap().clone();
        if declared[name].is_null() {
            in_force.push(Value::Null);
        }
        assert_eq!(output["properties"][name]["enum"], Value::Array(in_force), "{name}");
    }
}
