# Prefect deployments of the ShapeFlow pipeline (flow `shapeflow-pipeline`, flows/pipeline.py).
#
#   prefect work-pool create shapeflow-pool --type process
#   prefect --no-prompt deploy --all               # run from this folder
#   prefect worker start --pool shapeflow-pool
#   prefect deployment run 'shapeflow-pipeline/on-demand' --param catalog_name=demo --watch
#
# The code is local: nothing is pushed, and the flow runs where the worker runs, from this folder (the
# pull step below), so that the relative paths of data_catalog.yaml resolve. The worker's machine needs
# the project installed and PREFECT_API_URL pointing at the server.
name: shapeflow-pipeline
prefect-version: "3.9"

# `pwd` at deploy time: the absolute path of this project, baked into the deployments' pull step
# (a process worker starts each flow run in a fresh temporary folder).
build:
  - prefect.deployments.steps.run_shell_script:
      id: project-root
      script: pwd
      stream_output: false

push: null

pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ project-root.stdout }}"

# Every flow run gets the runtime settings the `shapeflow` command sets for itself (flows/runtime.py
# QUIET_ENV: torch threads that sleep instead of spinning when they wait, quiet logs, no telemetry): a process
# worker starts each flow run with these environment variables (job_variables.env).
definitions:
  work_pool: &work_pool
    name: shapeflow-pool
    work_queue_name: default
    job_variables:
      env:
        OMP_WAIT_POLICY: PASSIVE
        DO_NOT_TRACK: "1"
        PREFECT_SERVER_ANALYTICS_ENABLED: "false"
        PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS: "90"
        PREFECT_UI_ENABLED: "false"
        DASK_LOGGING__DISTRIBUTED: warning
        PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL: WARNING

# Entrypoints are module paths (flows.pipeline:pipeline_flow), not file paths: loading flows/pipeline.py
# as a script puts flows/ first on sys.path, where it shadows the `pipeline` package.
deployments:
  # Nightly reprocessing of the built-in catalog: only new or changed shapes do work (incremental).
  - name: nightly-demo
    description: Nightly incremental reprocessing of the `demo` catalog (all stages).
    entrypoint: flows.pipeline:pipeline_flow
    tags: [shapeflow, nightly]
    schedules:
      - cron: "0 3 * * *"
        timezone: UTC
        active: true
    parameters:
      catalog_name: demo
      catalog_file: data_catalog.yaml
      stages: all
      dask_address: null
      show_progress: false
    work_pool: *work_pool

  # Runs on demand; every parameter may be overridden with `--param key=value`, e.g.
  #   --param catalog_name=demo_tables --param stages=preprocess,train --param preset=light
  #   --param steps=500 --param retrain=true --param dask_address=tcp://scheduler-host:8786
  - name: on-demand
    description: One pipeline run with parameters (catalog, stages, model preset, Dask scheduler).
    entrypoint: flows.pipeline:pipeline_flow
    tags: [shapeflow]
    parameters:
      catalog_name: demo
      catalog_file: data_catalog.yaml
      stages: all
      preset: null
      steps: null
      retrain: false
      dask_address: null
      workers: 2
      fail_on_error: false
      show_progress: false
    work_pool: *work_pool
