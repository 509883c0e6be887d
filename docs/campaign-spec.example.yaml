# A dicvd campaign spec: the user's contract with dicvd. Paths are relative to this file.
campaign: skidpad-2026-12          # letters, digits, . - _ only (no / or ..)
description: steady-state circles, Correvit on the front bumper
rig:
  file: rig.yaml                   # cameras (size, fps, pixel size, lens; optional K/dist), mount
  calibration:                     # EITHER target images, one folder per camera ...
    images:
      left: calib/left
      # right: calib/right         # stereo rig: same number of views, same order
      # left: {images: calib, pattern: 'left*.jpg'}   # one folder for both cameras: a file pattern each
    target: {type: chessboard, cols: 9, rows: 6, square_mm: 25.0}   # inner corners; or circles/acircles
    # file: calib/rig_calibration.yaml   # ... OR a calibration file (dicvd or OpenCV intrinsics.yml)
  mount:                           # camera -> vehicle (vehicle frame: x forward, y left, z up)
    height_mm: 300.0               # optical centre above the ground
    rpy_deg: [180.0, 0.0, -90.0]   # roll, pitch, yaw (x-y-z extrinsic); this one: looking down, top of the image forward, image x to the right
  # stereo_baseline_mm: 120.0      # stereo rig: checked against the calibration (2 %)
# execution:                       # where the runs are processed (dicvd campaign run --workers / --dask override it)
#   workers: 2                     # a local Dask cluster of 2 worker processes, runs at once (0: one after the other, the default)
#   threads_per_worker: 1          # runs at once on each worker (default 1)
#   # dask: tcp://10.0.0.5:8786    # OR an existing Dask scheduler (its workers need the store's path and dicvd)
defaults:                          # stage parameters for every run (dicvd run --set overrides them)
  ingest: {compressor: lz4}
runs:
  - name: run01
    notes: 40 km/h, slip set points 0/2/5 deg
    frames:                        # per camera: {images: FOLDER} | {video: FILE} | {camera: GENICAM_ID}
      left: {images: run01/cam0}   # PNG/TIFF/BMP, 8 or 16 bit, sorted by name
      # left: {images: run01/cams, pattern: 'cam0_*.png',   # only these files (a folder of several cameras)
      #        timestamps: {file: run01/cams/frames.csv, frame_id: frame_id,   # the camera's frame ids and
      #                     time: {channel: timestamp_us, unit: us}}}           # clock, a row per image ...
      #        # timestamps: {names: '_id(?P<frame_id>\d+)_t(?P<time>\d+)', unit: us}   # ... or in the file names
    fps: 200.0                     # nominal frame rate (Hz)
    daq:
      file: run01/daq.csv          # .csv, .parquet, .mf4 (ASAM MDF4) or .tdms (NI)
      time: {channel: time_s, unit: s}
      trigger: {channel: trigger_V, threshold: 2.5, hysteresis: 0.5}   # one rising edge per frame
      bad_samples: refuse          # empty/infinite/absurd trigger cells, ragged rows: refuse the log (default),
                                   # or drop: leave those rows out (the count is printed and kept in the summary)
      channels:                    # name in dicvd: {channel in the file, its unit}
        wheel_speed: {channel: wheel_rpm, unit: rpm}
    reference:                     # reference sensors, each from its own file and clock
      correvit:
        file: run01/correvit.csv
        time: {channel: t, unit: s}
        clock_offset_s: -2.5       # added to the sensor's clock to give DAQ time ...
        # sync: {channel: sync, daq_channel: sync_V}   # ... or found from a shared sync channel
        channels:
          speed: {channel: v, unit: km/h}
          slip_angle: {channel: angle, unit: deg}
        bad_samples: refuse        # infinite/absurd values, ragged rows: refuse the file (default), or drop
    measurements:                  # what to measure on this run
      sideslip: {methods: [planar, pose]}   # + stereo on a stereo rig; optional segments: [{setpoint_deg, t_start_s, t_end_s}]
      # slip_ratio:                 # a camera at the tyre-road contact (thesis ch. 6)
      #   mount: {height_mm: 85.0, rpy_deg: [-98.8, 0.0, 70.0], xyz_mm: [423.0, -201.0, 85.0]}  # from the contact point
      #   window: {contact_row_px: 274, column_px: 319.5, tyre_x0_px: 300, tyre_x1_px: 639}  # + above_px, below_px, ...
      #   tyre_radius_mm: 330.0
      #   wheel_speed: daq.wheel_speed     # SOURCE.CHANNEL: daq or a reference sensor
      #   road_speed: gps.speed
      #   force: wft.fx
      #   brake_pressure: daq.brake_pressure
      #   rolling_radius: wheel.rolling_radius
    params:                        # stage parameters for this run only
      ingest: {workers: 2}
