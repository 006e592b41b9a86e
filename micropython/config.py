"""Settings of the ESP32 application (main.py); docs/esp32.md has the wiring.

Every number carries its unit and where it comes from: the paper, the ROBOTIS e-Manual
(Protocol 1.0 and RX-64 pages), the ESP32 / MicroPython documentation, or "our choice"
when nothing dictates it. ``nlsoft-min deploy`` copies this file to the board and sets
WEIGHTS_FILE; edit the rest here (or on the board) to match your rig.

Servo mapping (rig.ServoMap): the command u_i [rad] of servo i becomes the goal position

    ticks_i = clip(round(SERVO_ZERO_TICKS[i] + SERVO_SIGN[i] * u_i * 1024 / (300 deg)),
                   SERVO_TICK_LIMITS[i])

so u = 0 is the servo's centre (512 ticks = 150 deg) unless SERVO_ZERO_TICKS moves it,
and SERVO_SIGN = -1 turns a servo mounted the other way round.
"""

# ------------------------------------------------------------------------ loop
RATE_HZ = 120  # [Hz] the paper's sampling rate (8.33 ms), the rate the models were trained at
AUTORUN = True  # [bool] main.py starts the application at boot on an ESP32; False: REPL only
# "run": track path.json on the rig (main.main); "hil": hardware in the loop (main.hil), the
# host's twin sends the sensors and takes the commands over LINK_UART (docs/protocol.md)
MODE = "run"

# ------------------------------------------------------------------------ files on the flash
WEIGHTS_FILE = "weights/gru.json"  # model weights (nlsoft-min deploy --weights sets this line)
PATH_FILE = "path.json"  # reference path written by nlsoft-min deploy (dt_s, u0, y0; points
# in the file it names, path.f32)
CALIBRATION_FILE = "calibration.json"  # per-channel sensor maxima, written by App.calibrate

# ------------------------------------------------------------------------ controller
# Keyword arguments of nlsoft.controller.ControllerConfig; unnamed settings keep its
# defaults, tuned on the twin with the shipped GRU (docs/controller.md). N = 12 samples
# = 100 ms of horizon at 120 Hz; "chain" is the derivative mode the twin tracked best with.
# Literal values only: nlsoft-min deploy reads this dict on the host to check the start
# pose against its limits (u_min_rad, u_max_rad [rad]; the defaults are the twin's).
CONTROLLER = {"N": 12, "mode": "chain"}

# ------------------------------------------------------------------------ sensors
SENSOR_SOURCE = "adc"  # "adc": 11 ESP32 ADC pins; "serial": lines from a sensor board
# GPIO numbers of the 11 channels, in the order of the model's l_1 .. l_11. The first six
# are ADC1 (GPIO 32-39 on an ESP32-WROOM), the last five ADC2, which the ESP32 cannot read
# while Wi-Fi is on (ESP-IDF ADC documentation); strapping pins 0, 2, 12, 15 are avoided.
ADC_PINS = (36, 39, 34, 35, 32, 33, 25, 26, 27, 14, 13)
# machine.ADC attenuation. At 11 dB the ESP32 reads 150 .. 2450 mV accurately (ESP32
# datasheet, ESP-IDF ADC documentation); above that the reading bends and saturates before
# 3.3 V: keep the sensors' full-scale voltage under ~2.45 V.
ADC_ATTEN = "ATTN_11DB"
# UART of the sensor board (SENSOR_SOURCE = "serial"): MicroPython machine.UART id and
# pins [GPIO] (our choice; UART1's default pins are the flash's on a WROOM), 115200 bps
# [bit/s]: 120 lines/s of up to 11 x 6 characters need ~80 kbit/s.
SENSOR_UART = {"id": 1, "baudrate": 115200, "tx": 19, "rx": 18}
SENSOR_MAX_STALE_READS = 3  # [samples] reads without a new line before the stream is gone

# ------------------------------------------------------------------------ Dynamixel bus
# UART 2 on GPIO 23 (TX) / 22 (RX), free on WROOM and WROVER modules alike (UART2's default
# pins, GPIO 17 / 16, belong to the PSRAM on WROVER and PICO-D4 modules). 57600 bit/s is the
# RX-64's factory Baud Rate (register 4 = 34, e-Manual). A 14-byte SYNC_WRITE then takes
# 2.4 ms of the 8.3 ms period; set the servos to 1 Mbit/s (register 4 = 1) with Dynamixel
# Wizard and put 1000000 here to cut that to 0.14 ms.
DXL_UART = {"id": 2, "baudrate": 57600, "tx": 23, "rx": 22}
DXL_DIR_PIN = 4  # [GPIO] transceiver direction: high = transmit (e-Manual, DIRECTION485)
SERVO_IDS = (1, 2)  # Dynamixel IDs of servo 1 and 2 (factory ID is 1: give one of them 2)
SERVO_ZERO_TICKS = (512, 512)  # [ticks] goal at u = 0 rad: the centre, 150 deg (e-Manual)
SERVO_SIGN = (1, 1)  # +1: increasing u increases the goal position; check on your rig
# [ticks] goal limits per servo. The controller's range -100 .. 50 deg maps to 171 .. 683
# with the settings above; 150 .. 700 adds ~6 deg of margin. Set them to your rig's safe
# range (tendons taut, mesh not overstretched) before the first run.
SERVO_TICK_LIMITS = ((150, 700), (150, 700))
START_MOVING_SPEED = 100  # [0.111 rpm] ~11 rpm for the moves to the start and calibration poses
CONTROL_MOVING_SPEED = 0  # [0.111 rpm] 0 = full speed, no speed control (e-Manual), in the loop
START_SETTLE_S = 2.0  # [s] at the start pose before the loop (the twin's runs settle 1 s)

# ------------------------------------------------------------------------ servo status
# Commands go out as SYNC_WRITE broadcasts, which no servo answers; a READ is answered with
# the servo's Error byte (e-Manual, Status Packet) and the value read, which needs the bus's
# RX line (docs/esp32.md, "Servo status"). Every servo must answer a READ of its Torque
# Limit before the torque goes on, and while it is on one servo in turn is asked again
# every SERVO_STATUS_EVERY samples (an alarm shutdown sets the limit to 0).
SERVO_STATUS_EVERY = 60  # [samples] 0.5 s at 120 Hz (our choice); 0: never ask (no RX wired)
# [us] from the end of the request to its whole answer: the RX-64's Return Delay Time (0.5
# ms from the factory, e-Manual address 5) and 8 bytes at 57600 bit/s (1.4 ms), with margin
SERVO_REPLY_TIMEOUT_US = 3000
SERVO_STATUS_MISSES = 3  # [READs] of one servo in a row without an answer before a safe stop
# Error bits (nlsoft.dynamixel.ERROR_BITS) that make a safe stop (our choice): overheating
# and overload, on which the RX-64 cuts its own torque (factory Alarm Shutdown, e-Manual
# address 18), a supply outside its voltage limits, and an angle-limit error: a goal it does
# not go to.
SERVO_STOP_ERRORS = ("input voltage", "angle limit", "overheating", "overload")

# ------------------------------------------------------------------------ calibration
# Poses [deg] (servo 1, servo 2) driven through by App.calibrate, which keeps the maximum of
# every channel (the authors' normalisation, docs/facts.md; their poses are not published): the
# start pose, the corners of the command square, its centre, and back to the start pose.
CALIBRATION_POSES_DEG = ((-70.0, -50.0), (-100.0, -100.0), (50.0, -100.0), (50.0, 50.0),
                         (-100.0, 50.0), (-25.0, -25.0), (-70.0, -50.0))
CALIBRATION_MOVE_S = 1.5  # [s] linear ramp of the goal from one pose to the next
CALIBRATION_DWELL_S = 1.0  # [s] held at each pose while sampling

# ------------------------------------------------------------------------ safety
# [ms] machine.WDT timeout (>= 1 s; older ESP32 ports round it down to whole seconds).
# Our choice, not measured on an ESP32: on this project's x86 host a stock-firmware step
# (WebAssembly MicroPython) took up to 0.65 s; an ESP32 is slower. Shorten it on ulab
# firmware; on stock firmware a step that outlasts it resets the board.
WATCHDOG_MS = 5000
FAULT_STOP_STEPS = 12  # [samples] consecutive controller faults (0.1 s) before a safe stop
# [periods] consecutive periods late by more than OVERRUN_STOP_LATE before a safe stop (0:
# never). The models were trained at RATE_HZ; a loop that cannot keep it runs them on a
# time step they never saw. Stock firmware's pure-Python arrays overrun every period
# (docs/esp32.md, "Firmware"): set 0 there for bring-up only.
OVERRUN_STOP_STEPS = 12
OVERRUN_STOP_LATE = 0.05  # [share of the period] 5 %, as data.RATE_TOLERANCE for logs

# ------------------------------------------------------------------------ telemetry
TELEMETRY_EVERY = 120  # [samples] one line per second at 120 Hz
TELEMETRY_UART = None  # None: print() to the USB REPL; or a dict like DXL_UART for a UART

# ------------------------------------------------------------------------ host link
# The binary link to the host (docs/protocol.md): a 3.3 V USB-serial adapter on UART1's pins
# (free unless SENSOR_SOURCE = "serial", which needs them). At 921600 bit/s a HIL sample's
# frames (34 bytes up, 65 down) take 0.4 and 0.7 ms; 115200 bit/s works too but carries the
# 65 bytes in 5.6 ms of the 8.3 ms period (docs/protocol.md, "Sizes at 120 Hz"; our choice).
LINK_UART = {"id": 1, "baudrate": 921600, "tx": 19, "rx": 18}
LINK_STREAM = False  # [bool] MODE "run": also send every sample's sensors and telemetry to
# the host on LINK_UART, for nlsoft-min log
HIL_HOLD_TICKS = 2  # [samples] without sensors before the board holds its last command
HIL_STOP_S = 0.5  # [s] without sensors before the board turns the torque off (safe stop)
HIL_POLL_US = 200  # [us] between polls of the link while waiting for frames (our choice)
HIL_MAX_UPLOAD_BYTES = 131072  # [bytes] largest weights file or reference path accepted:
# a 40 s path at 120 Hz is 4801 points x 24 bytes = 115 kB
