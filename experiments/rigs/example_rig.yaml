# A rig file for the paper's rig: a BenQ DLP projector (1920x1080) on the second display
# output and a FLIR Oryx 10GigE camera (3200x3000 raw Bayer), read through FLIR's Spinnaker
# GenTL producer with harvesters. Copy it, change what differs on your rig, then
#
#   python -m hw.calibrate --rig my_rig.yaml            # LUT, settle time, black frames, latency
#   sssjax acquire --rig my_rig.yaml --plan paper --out sessions/soap-front
#
# docs/capturing.md walks through it. Relative paths are relative to this file's folder.
# Unknown keys are errors (they are usually typos).

name: benq-oryx             # recorded in every session's session.json (rig.name)

projector:
  backend: pyglet           # pyglet: a fullscreen OpenGL window; virtual: the simulator
  width: 1920               # the projector's native resolution; the monitor must be in this
  height: 1080              #   mode, and the window is checked to cover it pixel for pixel
  monitor:                  # which display output is the projector: by name, geometry, or both
    name: HDMI-1            #   `python -c "from hw.projector import list_monitors; print(list_monitors())"`
    geometry: [1920, 0, 1920, 1080]   # [x, y, width, height] on the desktop (or "1920x1080+1920+0")
  # lut: benq.lut.npy       # linear -> display LUT (L, 3) uint8; default: calibration.lut below,
                            #   else none (identity: patterns are shown gamma-encoded: uncalibrated)
  vsync: true
  flips: 2                  # buffer swaps per pattern; 2 makes sure the frame has been scanned out
  # display: ":0"           # X11 display name (default: $DISPLAY)

camera:
  backend: harvesters       # harvesters (any GenICam camera), pyspin (FLIR PySpin), tethered, virtual
  serial: "21123456"        # DeviceSerialNumber; leave out to take the first camera found
  # cti: [Spinnaker_GenTL.cti]   # GenTL producer file(s); default $SSSJAX_GENTL_CTI, then every
                            #   *.cti in $GENICAM_GENTL64_PATH (the vendor SDK sets this)
  pixel_format: BayerRG12p  # BayerRG12p / BayerRG12Packed / BayerRG16 (unpacked by harvesters);
                            #   any Bayer layout works (BayerGB..., BayerBG..., BayerGR...)
  exposure_us: 20000        # ExposureTime in µs (ExposureAuto is switched off); null keeps the camera's
  gain_db: 0.0              # Gain in dB (GainAuto off); GammaEnable is switched off when present
  trigger: software         # software (TriggerMode On, TriggerSource Software), free_run, or auto
  timeout_s: 5.0            # a frame not delivered in time is retried (acquisition.retries)
  # black_level: 256        # sensor units, one number or [R, G1, G2, B]; default: the calibrated
                            #   black frames at this exposure (calibration.black)
  # white_level: 4095       # default: from the pixel format (12 bit: 4095, 16 bit: 65535)

  # A tethered camera (e.g. a DSLR through gphoto2) writes raw files instead:
  # backend: tethered
  # folder: tethered_shots                 # where the raw files appear
  # command: gphoto2 --capture-image-and-download --filename {folder}/shot_{shot}.%C
  # timeout_s: 30
  # width: 6000                            # optional: otherwise one probe shot is taken
  # height: 4000
  # cfa: RGGB

acquisition:
  # settle_s: 0.15          # wait after each pattern change; default: calibration.settle_s, else 0.1
  retries: 2                # retries of a timed-out, stale, dropped or incomplete frame
  black_frames: 32          # black frames in the paper plan (>= 32: see docs/fidelity.md)

plan:
  dot_spacing: 55           # the paper's dot grid (55 x 55 = 3025 shifts)
  # dot_shifts: [[0, 0], [0, 27], [27, 0], [27, 27]]   # a subset of shifts instead of all
  relight: [red_white, green_white, gradient]
  p0: 4.0                   # PSP high-frequency period (projector px)
  steps: 3                  # PSP phase steps

# calibration: written by `python -m hw.calibrate`; sessions record it in session.json.
