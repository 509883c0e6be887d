# Prefect deployments of dicvd (offline, on this machine's `dicvd server`). From the repository root:
#   dicvd --store /data/store server start          # a Prefect server and a worker on pool dicvd-local
#   eval "$(dicvd --store /data/store server env)"  # this shell then uses that server, offline
#   DICVD_SPEC=/data/skidpad/campaign.yaml prefect --no-prompt deploy --all --prefect-file deploy/prefect.yaml
#   prefect deployment run dicvd-campaign-spec/campaign         # once, now
#   prefect deployment schedule ls dicvd-campaign-spec/campaign # the nightly schedule, off
#   prefect deployment schedule resume dicvd-campaign-spec/campaign SCHEDULE_ID   # on
#   dicvd --store /data/store server stop
name: dicvd
prefect-version: 3.9.0

# The worker runs flows from this checkout (no pull step fetches code: it is already here).
pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ $DICVD_REPO }}"

deployments:
  - name: campaign
    description: >-
      Validate a campaign spec and process its rig and runs (cached stages: a night with nothing
      new costs a cache check per stage). A failed run is listed with its reason in `dicvd ls`;
      the others are processed.
    entrypoint: flows/campaign.py:campaign_from_spec
    parameters:
      spec_path: "{{ $DICVD_SPEC }}"
      store_root: "{{ $DICVD_STORE }}"
    work_pool:
      name: dicvd-local
    schedules:
      - cron: "0 2 * * *"      # nightly, 02:00 UTC
        timezone: UTC
        active: false          # off until you switch it on (prefect deployment schedule resume)
  - name: watch
    description: >-
      One pass over the campaign folder of the spec: process the runs that appeared or changed
      since the last pass (their files, their spec entry, the rig); a run whose files are still
      changing waits for the next pass. The watcher's state is campaigns/<campaign>/watch.json.
    entrypoint: flows/watch.py:watch_campaign
    parameters:
      spec_path: "{{ $DICVD_SPEC }}"
      store_root: "{{ $DICVD_STORE }}"
      quiet_s: 10              # a run's files must hold still this long before it is processed
    work_pool:
      name: dicvd-local
    concurrency_limit: 1       # passes never overlap
    schedules:
      - interval: 600          # every 10 minutes
        active: false          # off until you switch it on
  - name: run
    description: Process one run of a campaign whose spec is in the store.
    entrypoint: flows/run.py:run_stored
    parameters:
      store_root: "{{ $DICVD_STORE }}"
    work_pool:
      name: dicvd-local
