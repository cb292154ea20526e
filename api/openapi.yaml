openapi: 3.1.0
info:
  title: hemirad render service
  version: 0.1.0
  summary: Progressive-refinement radiosity for glTF 2.0 scenes, as jobs over HTTP.
  description: |
    Submit a glTF scene as a job, watch it converge through progressively better snapshots
    (polling with ETags, or Server-Sent Events), and download PNG (tone-mapped sRGB) and EXR
    (linear radiance, W·m⁻²·sr⁻¹) images and the JSON report.

    Job states: `queued → running → converged | stopped | cancelled | failed`, and
    `queued → cancelled`. The last four are final; a finished job's results stay until it is
    deleted or until `expires_at` (its `retention_seconds` after it finished).

    Every error is `application/problem+json` (RFC 9457) with a human-readable `detail`; `type`
    is a stable `urn:hemirad:problem:*` name. Every response carries an `x-request-id` (echoed if
    the request sent one). All limits are server configuration and are named in the errors.
  license:
    name: MIT OR Apache-2.0
servers:
  - url: http://127.0.0.1:8080
paths:
  /v1/jobs:
    post:
      operationId: submitJob
      summary: Submit a scene as a job (or validate it with dry_run)
      description: |
        The body is a `.glb` (`model/gltf-binary`), a self-contained `.gltf` (`model/gltf+json`,
        buffers as `data:` URIs), or `multipart/form-data` with a part named `scene` (the
        `.gltf` or `.glb`), file parts that it refers to by relative URI (matched by each part's
        `filename`, which may contain `/`), and an optional `settings` part of JSON (the same
        fields as the query parameters, each checked even where a query parameter replaces it; a
        setting left to its default is left out, not `null`). URIs resolve only to parts of the
        same upload: absolute paths, `..`, `file:`, `http:` and every scheme but `data:` are
        refused with 422. Jobs without `time_limit` get the server's solve limit.
      parameters:
        - {name: width, in: query, schema: {$ref: '#/components/schemas/SettingsInput/properties/width'}}
        - {name: height, in: query, schema: {$ref: '#/components/schemas/SettingsInput/properties/height'}}
        - {name: elements, in: query, schema: {$ref: '#/components/schemas/SettingsInput/properties/elements'}}
        - {name: patch_elements, in: query, schema: {$ref: '#/components/schemas/SettingsInput/properties/patch_elements'}}
        - {name: hemicube, in: query, schema: {$ref: '#/components/schemas/SettingsInput/properties/hemicube'}}
        - {name: threshold, in: query, schema: {$ref: '#/components/schemas/SettingsInput/properties/threshold'}}
        - {name: max_shots, in: query, schema: {$ref: '#/components/schemas/SettingsInput/properties/max_shots'}}
        - {name: time_limit, in: query, schema: {$ref: '#/components/schemas/SettingsInput/properties/time_limit'}}
        - {name: camera, in: query, schema: {$ref: '#/components/schemas/SettingsInput/properties/camera'}}
        - {name: supersample, in: query, schema: {$ref: '#/components/schemas/SettingsInput/properties/supersample'}}
        - {name: exposure, in: query, schema: {$ref: '#/components/schemas/SettingsInput/properties/exposure'}}
        - {name: tonemap, in: query, schema: {$ref: '#/components/schemas/SettingsInput/properties/tonemap'}}
        - {name: bake, in: query, schema: {$ref: '#/components/schemas/SettingsInput/properties/bake'}}
        - {name: seed, in: query, schema: {$ref: '#/components/schemas/SettingsInput/properties/seed'}}
        - {name: fixed_hemicube, in: query, schema: {$ref: '#/components/schemas/SettingsInput/properties/fixed_hemicube'}}
        - {name: overshoot, in: query, schema: {$ref: '#/components/schemas/SettingsInput/properties/overshoot'}}
        - {name: adaptive, in: query, schema: {$ref: '#/components/schemas/SettingsInput/properties/adaptive'}}
        - {name: form_factors, in: query, schema: {$ref: '#/components/schemas/SettingsInput/properties/form_factors'}}
        - {name: weak_shot, in: query, schema: {$ref: '#/components/schemas/SettingsInput/properties/weak_shot'}}
        - {name: strong_shot, in: query, schema: {$ref: '#/components/schemas/SettingsInput/properties/strong_shot'}}
        - {name: sky, in: query, schema: {$ref: '#/components/schemas/SettingsInput/properties/sky'}}
        - {name: ground, in: query, schema: {$ref: '#/components/schemas/SettingsInput/properties/ground'}}
        - {name: meshing, in: query, schema: {$ref: '#/components/schemas/SettingsInput/properties/meshing'}}
        - name: dry_run
          in: query
          description: Validate and mesh the scene and return its statistics without queueing.
          schema: {type: boolean}
        - name: Idempotency-Key
          in: header
          description: The same key with the same request returns the original job; with a different request, 422.
          schema: {type: string, minLength: 1, maxLength: 255, pattern: '^[!-~]+$'}
      requestBody:
        required: true
        content:
          model/gltf-binary:
            schema: {type: string, contentMediaType: model/gltf-binary}
          model/gltf+json:
            schema: {$ref: '#/components/schemas/GltfDocument'}
          multipart/form-data:
            schema:
              type: object
              required: [scene]
              properties:
                scene:
                  description: The .gltf or .glb file.
                  type: string
                  contentMediaType: application/octet-stream
                settings:
                  $ref: '#/components/schemas/SettingsInput'
              maxProperties: 256
              propertyNames:
                description: >-
                  A part's name is a header parameter (RFC 7578): no control characters or quotes. A
                  file part's name is the relative path the scene's URIs use: `/`-separated segments,
                  none empty, `.` or `..`, without backslashes, `%`, `:`, `?` or `#`.
                pattern: '^([^\u0000-\u001f\u007f"\\%:?#/]{3,}|[^\u0000-\u001f\u007f"\\%:?#/.][^\u0000-\u001f\u007f"\\%:?#/]?|\.[^\u0000-\u001f\u007f"\\%:?#/.])(/([^\u0000-\u001f\u007f"\\%:?#/]{3,}|[^\u0000-\u001f\u007f"\\%:?#/.][^\u0000-\u001f\u007f"\\%:?#/]?|\.[^\u0000-\u001f\u007f"\\%:?#/.]))*$'
              additionalProperties:
                description: A file the scene refers to, named by its filename.
                type: string
                contentMediaType: application/octet-stream
            encoding:
              settings: {contentType: application/json}
            example:
              scene: '{"asset":{"version":"2.0"},"scene":0,"scenes":[{"nodes":[0,1,2]}],"nodes":[{"name":"floor","mesh":0},{"name":"light","mesh":1},{"name":"camera","camera":0,"translation":[0,0.6,1.2],"rotation":[-0.2164,0,0,0.9763]}],"materials":[{"name":"grey","pbrMetallicRoughness":{"baseColorFactor":[0.5,0.5,0.5,1],"metallicFactor":0}},{"name":"light","pbrMetallicRoughness":{"baseColorFactor":[0,0,0,1],"metallicFactor":0},"emissiveFactor":[1,1,1]}],"meshes":[{"primitives":[{"attributes":{"POSITION":0},"indices":2,"material":0}]},{"primitives":[{"attributes":{"POSITION":1},"indices":3,"material":1}]}],"buffers":[{"byteLength":120,"uri":"data:application/octet-stream;base64,AAAAvwAAAAAAAAC/AAAAPwAAAAAAAAC/AAAAPwAAAAAAAAA/AAAAvwAAAAAAAAA/zcxMvgAAAD/NzEy+zcxMPgAAAD/NzEy+zcxMPgAAAD/NzEw+zcxMvgAAAD/NzEw+AAACAAEAAAADAAIAAAABAAIAAAACAAMA"}],"bufferViews":[{"buffer":0,"byteOffset":0,"byteLength":48,"target":34962},{"buffer":0,"byteOffset":48,"byteLength":48,"target":34962},{"buffer":0,"byteOffset":96,"byteLength":12,"target":34963},{"buffer":0,"byteOffset":108,"byteLength":12,"target":34963}],"accessors":[{"bufferView":0,"componentType":5126,"count":4,"type":"VEC3","min":[-0.5,0,-0.5],"max":[0.5,0,0.5]},{"bufferView":1,"componentType":5126,"count":4,"type":"VEC3","min":[-0.2,0.5,-0.2],"max":[0.2,0.5,0.2]},{"bufferView":2,"componentType":5123,"count":6,"type":"SCALAR"},{"bufferView":3,"componentType":5123,"count":6,"type":"SCALAR"}],"cameras":[{"type":"perspective","perspective":{"yfov":0.8,"aspectRatio":1.3333,"znear":0.01}}]}'
              settings: {elements: 500, hemicube: 32, width: 32, height: 24}
      responses:
        '200':
          description: dry_run=true and the scene is valid; nothing was queued.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/DryRun'}
        '202':
          description: Accepted and queued (or, with `Idempotent-Replayed`, the job an earlier identical request created); poll `Location` or follow `links.events`.
          headers:
            Location:
              description: The job's URL.
              schema: {type: string}
            Retry-After:
              $ref: '#/components/headers/PollAfter'
            ETag:
              $ref: '#/components/headers/ETag'
            Idempotent-Replayed:
              description: '`true` when this is the job an earlier request with the same Idempotency-Key created.'
              schema: {type: string}
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Job'}
          links:
            getJob:
              operationId: getJob
              parameters: {id: '$response.body#/id'}
            deleteJob:
              operationId: deleteJob
              parameters: {id: '$response.body#/id'}
            cancelJob:
              operationId: cancelJob
              parameters: {id: '$response.body#/id'}
            getImagePng:
              operationId: getImagePng
              parameters: {id: '$response.body#/id'}
            getImageExr:
              operationId: getImageExr
              parameters: {id: '$response.body#/id'}
            getReport:
              operationId: getReport
              parameters: {id: '$response.body#/id'}
            getSceneGlb:
              operationId: getSceneGlb
              parameters: {id: '$response.body#/id'}
            followJob:
              operationId: followJob
              parameters: {id: '$response.body#/id'}
        '400': {$ref: '#/components/responses/Problem'}
        '413': {$ref: '#/components/responses/Problem'}
        '415': {$ref: '#/components/responses/Problem'}
        '422': {$ref: '#/components/responses/Problem'}
        '503': {$ref: '#/components/responses/Unavailable'}
    get:
      operationId: listJobs
      summary: List jobs, newest first
      parameters:
        - name: state
          in: query
          schema: {$ref: '#/components/schemas/State'}
        - name: limit
          in: query
          description: At most this many (default 100, at most 1000).
          schema: {type: integer, minimum: 0, maximum: 1000}
      responses:
        '200':
          description: The jobs
          content:
            application/json:
              schema: {$ref: '#/components/schemas/JobList'}
        '422': {$ref: '#/components/responses/Problem'}
  /v1/jobs/{id}:
    parameters:
      - $ref: '#/components/parameters/id'
    get:
      operationId: getJob
      summary: A job's state, progress and links
      parameters:
        - $ref: '#/components/parameters/IfNoneMatch'
      responses:
        '200':
          description: The job
          headers:
            ETag: {$ref: '#/components/headers/ETag'}
            Retry-After: {$ref: '#/components/headers/PollAfter'}
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Job'}
        '304': {$ref: '#/components/responses/NotModified'}
        '404': {$ref: '#/components/responses/Problem'}
    delete:
      operationId: deleteJob
      summary: Cancel the job if needed and delete it with its results
      responses:
        '204':
          description: Deleted
        '404': {$ref: '#/components/responses/Problem'}
  /v1/jobs/{id}/cancel:
    parameters:
      - $ref: '#/components/parameters/id'
    post:
      operationId: cancelJob
      summary: Stop a queued or running job (idempotent)
      description: A running solve stops within milliseconds; the job then reads `cancelled` and keeps its last snapshot.
      responses:
        '200':
          description: The job had already finished; nothing changed.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Job'}
        '202':
          description: Cancellation requested; the job becomes `cancelled` promptly.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Job'}
        '404': {$ref: '#/components/responses/Problem'}
  /v1/jobs/{id}/image.png:
    parameters:
      - $ref: '#/components/parameters/id'
    get:
      operationId: getImagePng
      summary: The latest snapshot as PNG (tone-mapped sRGB)
      description: While running, the latest snapshot (with the ambient term); once done, the final image. Size and display can be changed without solving again.
      parameters:
        - $ref: '#/components/parameters/width'
        - $ref: '#/components/parameters/height'
        - $ref: '#/components/parameters/exposure'
        - $ref: '#/components/parameters/tonemap'
        - $ref: '#/components/parameters/IfNoneMatch'
      responses:
        '200':
          description: The image
          headers:
            ETag: {$ref: '#/components/headers/ETag'}
            Hemirad-Snapshot: {$ref: '#/components/headers/Snapshot'}
          content:
            image/png:
              schema: {type: string, contentMediaType: image/png}
        '304': {$ref: '#/components/responses/NotModified'}
        '404': {$ref: '#/components/responses/Problem'}
        '409': {$ref: '#/components/responses/Problem'}
        '422': {$ref: '#/components/responses/Problem'}
  /v1/jobs/{id}/image.exr:
    parameters:
      - $ref: '#/components/parameters/id'
    get:
      operationId: getImageExr
      summary: The latest snapshot as OpenEXR (linear RGB radiance, coverage in A, 32-bit float)
      parameters:
        - $ref: '#/components/parameters/width'
        - $ref: '#/components/parameters/height'
        - $ref: '#/components/parameters/IfNoneMatch'
      responses:
        '200':
          description: The image
          headers:
            ETag: {$ref: '#/components/headers/ETag'}
            Hemirad-Snapshot: {$ref: '#/components/headers/Snapshot'}
          content:
            image/x-exr:
              schema: {type: string, contentMediaType: image/x-exr}
        '304': {$ref: '#/components/responses/NotModified'}
        '404': {$ref: '#/components/responses/Problem'}
        '409': {$ref: '#/components/responses/Problem'}
        '422': {$ref: '#/components/responses/Problem'}
  /v1/jobs/{id}/report.json:
    parameters:
      - $ref: '#/components/parameters/id'
    get:
      operationId: getReport
      summary: The CLI's JSON report for the job's latest snapshot
      description: Elements, shots, unshot fraction, stop reason (null while running), timings, warnings, energy and per-surface radiosity, as `hemirad render --report` writes it.
      parameters:
        - $ref: '#/components/parameters/IfNoneMatch'
      responses:
        '200':
          description: The report
          headers:
            ETag: {$ref: '#/components/headers/ETag'}
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Report'}
        '304': {$ref: '#/components/responses/NotModified'}
        '404': {$ref: '#/components/responses/Problem'}
        '409': {$ref: '#/components/responses/Problem'}
  /v1/jobs/{id}/scene.glb:
    parameters:
      - $ref: '#/components/parameters/id'
    get:
      operationId: getSceneGlb
      summary: The latest snapshot as baked binary glTF (the solved mesh with its light in COLOR_0)
      description: |
        While running, the latest snapshot; once done, the final one. The solved mesh as the
        camera render shows it: one primitive per input material with `POSITION`, `NORMAL`, the
        input's `TEXCOORD_n` and `COLOR_0` (linear float RGB, the job's `bake` mode), the input's
        node, mesh and material names, cameras and punctual lights. Light values are in one unit
        per file; `asset.extras.hemirad` gives it (`radiance_scale`, W·m⁻²·sr⁻¹ per unit) with the
        PNG's `exposure`, `tonemap` and `camera`, so radiometric values are recoverable and a viewer
        can show the file as the PNG looks.
      parameters:
        - $ref: '#/components/parameters/IfNoneMatch'
      responses:
        '200':
          description: The baked scene
          headers:
            ETag: {$ref: '#/components/headers/ETag'}
          content:
            model/gltf-binary:
              schema: {type: string, contentMediaType: model/gltf-binary}
        '304': {$ref: '#/components/responses/NotModified'}
        '404': {$ref: '#/components/responses/Problem'}
        '409': {$ref: '#/components/responses/Problem'}
  /v1/jobs/{id}/events:
    parameters:
      - $ref: '#/components/parameters/id'
    get:
      operationId: followJob
      summary: Server-Sent Events for the job
      description: |
        First a `state` event with the job as it is, then `progress` events (data: Progress plus
        `state`) as snapshots are published and a `state` event (data: Job) at every state change.
        The stream ends after the final state, or when the server shuts down. Event ids are the
        job's revision.
      responses:
        '200':
          description: The event stream
          content:
            text/event-stream:
              schema:
                description: One event of the stream.
                type: object
                required: [event, data]
                properties:
                  event: {type: string, enum: [state, progress]}
                  data:
                    type: string
                    contentMediaType: application/json
                    description: A Job (`state`) or a Progress with its `state` (`progress`).
                  id:
                    type: string
                    description: The job's revision.
                  retry: {type: integer}
        '404': {$ref: '#/components/responses/Problem'}
  /healthz:
    get:
      operationId: healthz
      summary: Liveness
      responses:
        '200':
          description: The process is serving
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Health'}
  /readyz:
    get:
      operationId: readyz
      summary: Readiness (503 while shutting down or while the queue is full)
      responses:
        '200':
          description: New jobs would be accepted
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Readiness'}
        '503': {$ref: '#/components/responses/Unavailable'}
  /metrics:
    get:
      operationId: metrics
      summary: Prometheus metrics (OpenMetrics text)
      description: hemirad_jobs{state}, hemirad_jobs_submitted_total, hemirad_jobs_finished_total{state}, hemirad_solver_shots_total, hemirad_solve_seconds (histogram), hemirad_jobs_rejected_full_total, hemirad_sse_clients, hemirad_http_requests_total{method,route,status}.
      responses:
        '200':
          description: The metrics
          content:
            application/openmetrics-text:
              schema: {type: string}
  /openapi.yaml:
    get:
      operationId: openapi
      summary: This document
      responses:
        '200':
          description: The OpenAPI document
          content:
            application/yaml:
              schema:
                type: object
                description: The OpenAPI 3.1 document, as YAML.
  /v1/settings:
    get:
      operationId: settingsSchema
      summary: The settings a job may give on this server, with their defaults and this server's limits
      description: |
        A JSON Schema of `SettingsInput` read off the settings' declaration: each setting's type,
        default, description, enum values and bounds under this server's configured caps (where
        `SettingsInput` states the default caps), with the server's solve limit as `time_limit`'s
        maximum and default. Properties come in declaration order. The web page builds its form from it.
      responses:
        '200':
          description: The schema
          content:
            application/json:
              schema: {$ref: '#/components/schemas/SettingsSchema'}
  /:
    get:
      operationId: page
      summary: The web page (submit scenes, watch jobs converge, view and download their outputs)
      parameters:
        - $ref: '#/components/parameters/IfNoneMatch'
      responses:
        '200': {$ref: '#/components/responses/Page'}
        '304': {$ref: '#/components/responses/NotModified'}
  /ui/app.css:
    get:
      operationId: pageStyle
      summary: The page's stylesheet
      parameters:
        - $ref: '#/components/parameters/IfNoneMatch'
      responses:
        '200': {$ref: '#/components/responses/Stylesheet'}
        '304': {$ref: '#/components/responses/NotModified'}
  /ui/app.js:
    get:
      operationId: pageScript
      summary: The page's script (an ES module)
      parameters:
        - $ref: '#/components/parameters/IfNoneMatch'
      responses:
        '200': {$ref: '#/components/responses/Script'}
        '304': {$ref: '#/components/responses/NotModified'}
  /ui/view3d.js:
    get:
      operationId: pageViewScript
      summary: The page's 3D view (an ES module)
      parameters:
        - $ref: '#/components/parameters/IfNoneMatch'
      responses:
        '200': {$ref: '#/components/responses/Script'}
        '304': {$ref: '#/components/responses/NotModified'}
  /ui/cornell.gltf:
    get:
      operationId: pageCornell
      summary: The built-in Cornell box, which the page offers as a scene
      parameters:
        - $ref: '#/components/parameters/IfNoneMatch'
      responses:
        '200': {$ref: '#/components/responses/Gltf'}
        '304': {$ref: '#/components/responses/NotModified'}
  /ui/vendor/three/LICENSE:
    get:
      operationId: threeLicense
      summary: three.js's licence (MIT)
      parameters:
        - $ref: '#/components/parameters/IfNoneMatch'
      responses:
        '200': {$ref: '#/components/responses/Text'}
        '304': {$ref: '#/components/responses/NotModified'}
  /ui/vendor/three/build/three.core.js:
    get:
      operationId: threeCore
      summary: three.js 0.187.0 as npm ships it, the core
      parameters:
        - $ref: '#/components/parameters/IfNoneMatch'
      responses:
        '200': {$ref: '#/components/responses/Script'}
        '304': {$ref: '#/components/responses/NotModified'}
  /ui/vendor/three/build/three.module.js:
    get:
      operationId: threeModule
      summary: three.js 0.187.0, the WebGL renderer and the module the page imports
      parameters:
        - $ref: '#/components/parameters/IfNoneMatch'
      responses:
        '200': {$ref: '#/components/responses/Script'}
        '304': {$ref: '#/components/responses/NotModified'}
  /ui/vendor/three/examples/jsm/controls/OrbitControls.js:
    get:
      operationId: threeOrbitControls
      summary: three.js 0.187.0, OrbitControls
      parameters:
        - $ref: '#/components/parameters/IfNoneMatch'
      responses:
        '200': {$ref: '#/components/responses/Script'}
        '304': {$ref: '#/components/responses/NotModified'}
  /ui/vendor/three/examples/jsm/loaders/GLTFLoader.js:
    get:
      operationId: threeGltfLoader
      summary: three.js 0.187.0, GLTFLoader
      parameters:
        - $ref: '#/components/parameters/IfNoneMatch'
      responses:
        '200': {$ref: '#/components/responses/Script'}
        '304': {$ref: '#/components/responses/NotModified'}
  /ui/vendor/three/examples/jsm/utils/BufferGeometryUtils.js:
    get:
      operationId: threeBufferGeometryUtils
      summary: three.js 0.187.0, BufferGeometryUtils (GLTFLoader imports it)
      parameters:
        - $ref: '#/components/parameters/IfNoneMatch'
      responses:
        '200': {$ref: '#/components/responses/Script'}
        '304': {$ref: '#/components/responses/NotModified'}
  /ui/vendor/three/examples/jsm/utils/SkeletonUtils.js:
    get:
      operationId: threeSkeletonUtils
      summary: three.js 0.187.0, SkeletonUtils (GLTFLoader imports it)
      parameters:
        - $ref: '#/components/parameters/IfNoneMatch'
      responses:
        '200': {$ref: '#/components/responses/Script'}
        '304': {$ref: '#/components/responses/NotModified'}
components:
  parameters:
    id:
      name: id
      in: path
      required: true
      description: The job id (a UUID).
      schema: {type: string, format: uuid}
    width:
      name: width
      in: query
      description: Image width, pixels; at most the server's image limit. A missing side follows the job's aspect ratio, up to that limit.
      schema: {$ref: '#/components/schemas/SettingsInput/properties/width'}
    height:
      name: height
      in: query
      description: Image height, pixels; at most the server's image limit (see width).
      schema: {$ref: '#/components/schemas/SettingsInput/properties/height'}
    exposure:
      name: exposure
      in: query
      description: PNG exposure, `auto` or stops (e.g. `-1.5`).
      schema: {$ref: '#/components/schemas/SettingsInput/properties/exposure'}
    tonemap:
      name: tonemap
      in: query
      description: PNG tone curve.
      schema: {$ref: '#/components/schemas/SettingsInput/properties/tonemap'}
    IfNoneMatch:
      name: If-None-Match
      in: header
      description: An ETag from an earlier answer; 304 if unchanged.
      schema: {type: string}
  headers:
    ETag:
      description: A strong validator (the job's revision, which never repeats, even across restarts; or the snapshot version, format and view).
      schema: {type: string}
    PollAfter:
      description: Seconds to wait before polling again (jobs not yet finished).
      schema: {type: integer}
    Snapshot:
      description: The snapshot version shown.
      schema: {type: integer}
  responses:
    Problem:
      description: An error (RFC 9457)
      content:
        application/problem+json:
          schema: {$ref: '#/components/schemas/Problem'}
    Unavailable:
      description: >-
        Queue full (refused before the upload's body is read), store full, too many uploads in flight
        (`uploads-busy`), storage failing, or shutting down; retry after `Retry-After` seconds.
      headers:
        Retry-After:
          schema: {type: integer}
      content:
        application/problem+json:
          schema: {$ref: '#/components/schemas/Problem'}
    NotModified:
      description: The representation named by If-None-Match is current.
      headers:
        ETag: {$ref: '#/components/headers/ETag'}
    Page:
      description: The page (with a Content-Security-Policy that keeps it to this origin), compiled into the server and revalidated on each use (`Cache-Control` is `no-cache`).
      headers:
        ETag: {$ref: '#/components/headers/ETag'}
      content:
        text/html:
          schema: {type: string}
    Stylesheet:
      description: A stylesheet of the page, compiled into the server and revalidated on each use (`Cache-Control` is `no-cache`).
      headers:
        ETag: {$ref: '#/components/headers/ETag'}
      content:
        text/css:
          schema: {type: string}
    Script:
      description: A script of the page (an ES module), compiled into the server and revalidated on each use (`Cache-Control` is `no-cache`).
      headers:
        ETag: {$ref: '#/components/headers/ETag'}
      content:
        text/javascript:
          schema: {type: string}
    Gltf:
      description: A glTF scene, compiled into the server and revalidated on each use (`Cache-Control` is `no-cache`).
      headers:
        ETag: {$ref: '#/components/headers/ETag'}
      content:
        model/gltf+json:
          schema: {type: string}
    Text:
      description: Plain text, compiled into the server and revalidated on each use (`Cache-Control` is `no-cache`).
      headers:
        ETag: {$ref: '#/components/headers/ETag'}
      content:
        text/plain:
          schema: {type: string}
  schemas:
    State:
      type: string
      enum: [queued, running, converged, stopped, cancelled, failed]
    Problem:
      type: object
      required: [type, title, status, detail]
      properties:
        type:
          type: string
          description: A `urn:hemirad:problem:*` name.
        title: {type: string}
        status: {type: integer}
        detail: {type: string}
        limit:
          type: integer
          description: The configured limit that was exceeded.
        setting:
          type: string
          description: The setting at fault.
      additionalProperties: false
    SettingsInput:
      type: object
      description: Job settings, every one optional (the defaults are `hemirad render`'s); the same names as the query parameters and the CLI's flags.
      properties:
        width:
          type: integer
          minimum: 1
          maximum: 4096
          description: 'Image width in pixels (default 512, or from the height and the camera''s aspect ratio, up to the image limit).'
        height:
          type: integer
          minimum: 1
          maximum: 4096
          description: 'Image height in pixels (default from the width and the camera''s aspect ratio, up to the image limit).'
        elements:
          type: integer
          minimum: 1
          maximum: 200000
          description: 'Element budget for meshing (receivers); default 20000, or with `time_limit` (and uniform meshing, no `hemicube`) the budget planned to fit the time.'
        patch_elements:
          type: integer
          minimum: 1
          maximum: 64
          default: 16
          description: 'Elements per shooting patch (1: every element shoots).'
        hemicube:
          type: integer
          minimum: 2
          maximum: 1024
          multipleOf: 2
          description: 'Hemicube resolution, pixels along the top face (even); default 128, with adaptive 256.'
        threshold:
          type: number
          exclusiveMinimum: 0
          exclusiveMaximum: 1
          default: 0.01
          description: 'Stop when unshot power falls below this fraction of the emitted power.'
        max_shots:
          type: integer
          minimum: 0
          maximum: 18446744073709551615
          description: 'Stop after this many shots.'
        time_limit:
          type: number
          exclusiveMinimum: 0
          exclusiveMaximum: 1000000000
          description: 'Stop after this many seconds of meshing and solving (at most the server''s solve limit, which jobs without one get). Given without `elements` and `hemicube`, and without `adaptive`, it also chooses the mesh and the hemicube resolution to fit the time.'
        camera:
          type: integer
          minimum: 0
          maximum: 4294967295
          description: 'Render from the N-th camera in scene-graph order (0-based); default the first perspective camera, else one that frames the scene.'
        supersample:
          type: integer
          minimum: 1
          maximum: 8
          default: 4
          description: 'Samples per pixel along each axis (box filter over the pixel''s footprint).'
        exposure:
          oneOf:
            - {type: string, const: auto}
            - {type: number, minimum: -64, maximum: 64}
          default: auto
          description: 'PNG exposure: `auto` (log-average luminance to 0.18) or stops, e.g. `-1.5`.'
        tonemap:
          type: string
          enum: [aces, reinhard, clamp]
          default: aces
          description: 'PNG tone curve.'
        bake:
          type: string
          enum: [radiance, irradiance]
          description: 'Baked glTF''s vertex colours: `radiance` (unlit white materials) or `irradiance` (radiance over the reflectance; materials keep their base-colour texture); default irradiance for materials with a base-colour texture, radiance for the rest.'
        seed:
          type: integer
          minimum: 0
          maximum: 18446744073709551615
          default: 0
          description: 'Seed of the per-shot hemicube rotations and eye positions.'
        fixed_hemicube:
          type: boolean
          default: false
          description: 'Shoot every hemicube from the shooter''s centroid in a fixed orientation (no randomisation).'
        overshoot:
          type: number
          minimum: 1
          maximum: 1.9
          description: 'Overshooting factor in 1..=1.9 (1: off); default from the scene''s mean reflectance.'
        adaptive:
          type: boolean
          default: false
          description: 'Start coarser and refine where the picture''s error is largest (within the same budget).'
        form_factors:
          type: string
          enum: [hemicube, hybrid, raycast]
          default: hybrid
          description: 'Form factors: `hemicube` only, `hybrid` (exact near field), or `raycast` (exact everywhere).'
        weak_shot:
          type: number
          minimum: 0
          maximum: 1
          default: 0.001
          description: 'Shots carrying less than this fraction of the emitted power render the hemicube at half resolution (0: never).'
        strong_shot:
          type: number
          minimum: 0
          maximum: 1
          default: 0.005
          description: 'Shots carrying more than this fraction of the emitted power render the hemicube at twice the resolution (0: never).'
        sky:
          oneOf:
            - {type: string, minLength: 1}
            - {type: number, minimum: 0, maximum: 1000000000}
          default: auto
          description: 'Sky radiance in W/(m² sr): `L` or `R,G,B` (uniform over the whole sphere, each at most 1e9), `overcast:L` or `overcast:R,G,B` (CIE overcast sky of zenith radiance L), `none`, or `auto` (a uniform sky of radiance 1 for a scene with no emissive surface and no light of its own, else none).'
        ground:
          type: number
          minimum: 0
          maximum: 0.999
          description: 'Add a diffuse ground of this reflectance under the scene''s bounding box, reaching far enough to catch its shadows (the CLI''s `--ground` alone: 0.5); absent: no ground.'
        meshing:
          type: integer
          minimum: 1
          maximum: 6
          description: 'Meshing rules, by version: 1 cuts the input where surfaces meet; 2 also along the hard shadows of suns and point lights; 3 also along the outlines of covers (a light panel just below the ceiling); 4 also along the penumbrae of strong area lights; 5 as 4, with cuts that survive degenerate input and adaptive meshes left without penumbra lines; 6 as 5, with a search for the element budget''s edge length that no longer stops short of it (4 to 6 are not yet the default); default: 3. The settings in force name the version, so a kept job is rebuilt to the mesh it was solved on.'
      additionalProperties: false
    Settings:
      type: object
      description: The settings in force, defaults and server limits applied (`null` where a setting follows from others).
      required: [width, height, elements, patch_elements, hemicube, threshold, max_shots, time_limit, camera, supersample, exposure, tonemap, bake, seed, fixed_hemicube, overshoot, adaptive, form_factors, weak_shot, strong_shot, sky, ground, meshing]
      properties:
        width:
          type: [integer, 'null']
          minimum: 1
          maximum: 4096
          description: 'Image width in pixels (default 512, or from the height and the camera''s aspect ratio, up to the image limit).'
        height:
          type: [integer, 'null']
          minimum: 1
          maximum: 4096
          description: 'Image height in pixels (default from the width and the camera''s aspect ratio, up to the image limit).'
        elements:
          type: integer
          minimum: 1
          maximum: 200000
          description: 'Element budget for meshing (receivers): the one given, the default 20000, or the one planned for `time_limit` (the report''s `budget` says why).'
        patch_elements:
          type: integer
          minimum: 1
          maximum: 64
          default: 16
          description: 'Elements per shooting patch (1: every element shoots).'
        hemicube:
          type: [integer, 'null']
          minimum: 2
          maximum: 1024
          multipleOf: 2
          description: 'Hemicube resolution, pixels along the top face (even); default 128, with adaptive 256.'
        threshold:
          type: number
          exclusiveMinimum: 0
          exclusiveMaximum: 1
          default: 0.01
          description: 'Stop when unshot power falls below this fraction of the emitted power.'
        max_shots:
          type: [integer, 'null']
          minimum: 0
          maximum: 18446744073709551615
          description: 'Stop after this many shots.'
        time_limit:
          type: [number, 'null']
          exclusiveMinimum: 0
          exclusiveMaximum: 1000000000
          description: 'Stop after this many seconds of meshing and solving (at most the server''s solve limit, which jobs without one get). Given without `elements` and `hemicube`, and without `adaptive`, it also chooses the mesh and the hemicube resolution to fit the time.'
        camera:
          type: [integer, 'null']
          minimum: 0
          maximum: 4294967295
          description: 'Render from the N-th camera in scene-graph order (0-based); default the first perspective camera, else one that frames the scene.'
        supersample:
          type: integer
          minimum: 1
          maximum: 8
          default: 4
          description: 'Samples per pixel along each axis (box filter over the pixel''s footprint).'
        exposure:
          oneOf:
            - {type: string, const: auto}
            - {type: number, minimum: -64, maximum: 64}
          default: auto
          description: 'PNG exposure: `auto` (log-average luminance to 0.18) or stops, e.g. `-1.5`.'
        tonemap:
          type: string
          enum: [aces, reinhard, clamp]
          default: aces
          description: 'PNG tone curve.'
        bake:
          type: [string, 'null']
          enum: [radiance, irradiance, null]
          description: 'Baked glTF''s vertex colours: `radiance` (unlit white materials) or `irradiance` (radiance over the reflectance; materials keep their base-colour texture); default irradiance for materials with a base-colour texture, radiance for the rest.'
        seed:
          type: integer
          minimum: 0
          maximum: 18446744073709551615
          default: 0
          description: 'Seed of the per-shot hemicube rotations and eye positions.'
        fixed_hemicube:
          type: boolean
          default: false
          description: 'Shoot every hemicube from the shooter''s centroid in a fixed orientation (no randomisation).'
        overshoot:
          type: [number, 'null']
          minimum: 1
          maximum: 1.9
          description: 'Overshooting factor in 1..=1.9 (1: off); default from the scene''s mean reflectance.'
        adaptive:
          type: boolean
          default: false
          description: 'Start coarser and refine where the picture''s error is largest (within the same budget).'
        form_factors:
          type: string
          enum: [hemicube, hybrid, raycast]
          default: hybrid
          description: 'Form factors: `hemicube` only, `hybrid` (exact near field), or `raycast` (exact everywhere).'
        weak_shot:
          type: number
          minimum: 0
          maximum: 1
          default: 0.001
          description: 'Shots carrying less than this fraction of the emitted power render the hemicube at half resolution (0: never).'
        strong_shot:
          type: number
          minimum: 0
          maximum: 1
          default: 0.005
          description: 'Shots carrying more than this fraction of the emitted power render the hemicube at twice the resolution (0: never).'
        sky:
          oneOf:
            - {type: string, minLength: 1}
            - {type: number, minimum: 0, maximum: 1000000000}
          default: auto
          description: 'Sky radiance in W/(m² sr): `L` or `R,G,B` (uniform over the whole sphere, each at most 1e9), `overcast:L` or `overcast:R,G,B` (CIE overcast sky of zenith radiance L), `none`, or `auto` (a uniform sky of radiance 1 for a scene with no emissive surface and no light of its own, else none).'
        ground:
          type: [number, 'null']
          minimum: 0
          maximum: 0.999
          description: 'Add a diffuse ground of this reflectance under the scene''s bounding box, reaching far enough to catch its shadows (the CLI''s `--ground` alone: 0.5); absent: no ground.'
        meshing:
          type: [integer, 'null']
          minimum: 1
          maximum: 6
          description: 'Meshing rules, by version: 1 cuts the input where surfaces meet; 2 also along the hard shadows of suns and point lights; 3 also along the outlines of covers (a light panel just below the ceiling); 4 also along the penumbrae of strong area lights; 5 as 4, with cuts that survive degenerate input and adaptive meshes left without penumbra lines; 6 as 5, with a search for the element budget''s edge length that no longer stops short of it (4 to 6 are not yet the default). The settings in force name the version, so a kept job is rebuilt to the mesh it was solved on.'
      additionalProperties: false
    SettingsSchema:
      type: object
      description: A JSON Schema (2020-12 vocabulary) of the settings object; see `GET /v1/settings`.
      required: [type, description, properties, additionalProperties]
      properties:
        type: {type: string, const: object}
        description: {type: string}
        properties:
          type: object
          description: One JSON Schema per setting, by name, in declaration order.
          additionalProperties:
            type: object
            required: [type, description]
            properties:
              type: {type: string, enum: [boolean, integer, number, string]}
              description: {type: string}
              default: {}
              enum:
                type: array
                items: {type: string}
              minimum: {type: number}
              maximum: {type: number}
              exclusiveMinimum: {type: number}
              exclusiveMaximum: {type: number}
              multipleOf: {type: integer, exclusiveMinimum: 0}
            additionalProperties: false
        additionalProperties: {type: boolean, const: false}
      additionalProperties: false
    GltfDocument:
      description: >-
        A glTF 2.0 JSON document (the Khronos glTF 2.0 schema) with its buffers and images as
        `data:` URIs. Whether it is a usable scene (indices within their vertices, accessors within
        their buffers, at least one triangle) is more than a JSON Schema can state: such a document
        is refused with 422 and the reason.
      type: object
      required: [asset]
      properties:
        asset:
          type: object
          required: [version]
          properties:
            version: {type: string, pattern: '^[0-9]+\.[0-9]+$'}
    Scene:
      type: object
      required: [file, triangles, elements, patches, emitters, cameras, width, height, warnings]
      properties:
        file: {type: string}
        triangles: {type: integer}
        elements: {type: integer}
        patches:
          type: integer
          description: Shooting patches.
        emitters: {type: integer}
        cameras: {type: integer}
        width:
          type: integer
          description: Image width, pixels.
        height: {type: integer}
        warnings:
          type: array
          items: {type: string}
      additionalProperties: false
    Progress:
      type: object
      required: [shots, unshot_fraction, elapsed_seconds, elements, snapshot]
      properties:
        shots: {type: integer}
        unshot_fraction:
          type: number
          description: Unshot / emitted power.
        elapsed_seconds: {type: number}
        elements: {type: integer}
        snapshot:
          type: integer
          description: Version of the latest snapshot (0 before the first).
      additionalProperties: false
    Links:
      type: object
      required: [self, image_png, image_exr, report, scene_glb, events, cancel]
      properties:
        self: {type: string}
        image_png: {type: string}
        image_exr: {type: string}
        report: {type: string}
        scene_glb: {type: string}
        events: {type: string}
        cancel: {type: string}
      additionalProperties: false
    Job:
      type: object
      required: [id, state, created_at, started_at, finished_at, expires_at, retention_seconds, progress, stop_reason, reason, settings, scene, links, request_id]
      properties:
        id: {type: string, format: uuid}
        state: {$ref: '#/components/schemas/State'}
        created_at: {type: string, format: date-time}
        started_at: {type: [string, 'null'], format: date-time}
        finished_at: {type: [string, 'null'], format: date-time}
        expires_at:
          type: [string, 'null']
          format: date-time
          description: When the results will be deleted (once finished).
        retention_seconds:
          type: integer
          description: How long results stay after the job finishes.
        progress: {$ref: '#/components/schemas/Progress'}
        stop_reason:
          type: [string, 'null']
          enum: [converged, max_shots, time_limit, cancelled, not_finite, null]
        reason:
          type: [string, 'null']
          description: Why the job failed or was cancelled.
        settings: {$ref: '#/components/schemas/Settings'}
        scene: {$ref: '#/components/schemas/Scene'}
        links: {$ref: '#/components/schemas/Links'}
        request_id:
          type: [string, 'null']
          description: The x-request-id of the submission.
      additionalProperties: false
    JobList:
      type: object
      required: [jobs]
      properties:
        jobs:
          type: array
          items: {$ref: '#/components/schemas/Job'}
      additionalProperties: false
    DryRun:
      type: object
      required: [valid, scene, settings]
      properties:
        valid: {type: boolean}
        scene: {$ref: '#/components/schemas/Scene'}
        settings: {$ref: '#/components/schemas/Settings'}
      additionalProperties: false
    Report:
      type: object
      description: The report of `hemirad render --report` (see its fields there); `stop_reason` is null while running.
      required: [elements, shots, unshot_fraction, stop_reason, timings, warnings, surfaces, settings, scene, energy, ambient_irradiance, max_row_sum]
      properties:
        elements: {type: integer}
        shots: {type: integer}
        unshot_fraction: {type: number}
        stop_reason: {type: [string, 'null']}
        timings: {type: object}
        warnings:
          type: array
          items: {type: string}
        surfaces:
          type: array
          items: {type: object}
        settings: {type: object}
        scene: {type: object}
        energy: {type: object}
        ambient_irradiance:
          type: array
          items: {type: number}
        max_row_sum: {type: number}
        budget:
          description: >-
            What the time limit chose when the job left the mesh and the hemicube resolution to it
            (`time_limit` given, uniform meshing, neither `elements` nor `hemicube`): the element
            budget, the resolution and the predicted seconds, and the pilot solve they were
            predicted from. Null otherwise.
          type: [object, 'null']
    Health:
      type: object
      required: [status]
      properties:
        status: {type: string, enum: [ok]}
      additionalProperties: false
    Readiness:
      type: object
      required: [status, queued, queue_capacity, running, workers]
      properties:
        status: {type: string, enum: [ready]}
        queued: {type: integer}
        queue_capacity: {type: integer}
        running: {type: integer}
        workers: {type: integer}
      additionalProperties: false
