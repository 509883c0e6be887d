# A dicvd campaign spec: the user's contract with dicvd. Paths are relative to this file.
campaign: demo-sideslip            # letters, digits, - _ . only (no / or ..)
rig:
  file: rig.yaml                   # cameras (size, fps, pixel size, lens), optional K/dist, stereo, mount
  calibration:                     # either `file:` (an OpenCV-style YAML from a previous calibration) ...
    images:                        # ... or target images, one folder per camera
      left: calib/left
      right: calib/right           # only for a stereo rig
    target: {type: chessboard, cols: 9, rows: 6, square_mm: 25.0}   # inner corners; or circles / acircles
  mount:                           # camera-to-vehicle transform (vehicle: x forward, y left, z up)
    height_mm: 300.0               # optical centre above the ground
    rpy_deg: [180.0, 0.0, -90.0]   # camera frame -> vehicle frame, roll-pitch-yaw (xyz, extrinsic), degrees
  stereo_baseline_mm: 120.0        # only for a stereo rig; checked against the calibration
runs:
  - name: run01
    frames:                        # per camera: {images: FOLDER} | {video: FILE} | {camera: GENICAM_ID}
      left: {images: run01/cam0}
    fps: 200.0                     # nominal frame rate (Hz)
    daq:
      file: run01/daq.csv          # .csv, .parquet, .mf4 or .tdms
      time: {channel: time_s, unit: s}
      trigger: {channel: trigger_V, threshold: 2.5, hysteresis: 0.5}
      channels:                    # name in dicvd -> channel in the file, with its unit
        wheel_speed: {channel: wheel_rpm, unit: rpm}
    reference:                     # reference sensors, each from its own file and clock
      correvit:
        file: run01/correvit.csv
        time: {channel: t, unit: s}
        clock_offset_s: 0.0        # added to the sensor's time to get DAQ time
        channels:
          speed: {channel: v, unit: km/h}
          slip_angle: {channel: angle, unit: deg}
    measurements:
      sideslip: {methods: [planar, pose]}
