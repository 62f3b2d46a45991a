/* A stand-in for libHD (OpenHaptics HDAPI) for the tests: never shipped as the driver.
 *
 * It exports the HD functions omni_server's driver binds, with the signatures and constants of
 * hdDefines.h / hdDevice.h / hdScheduler.h (OpenHaptics 3.x, Linux x86_64). A scheduler thread
 * calls the scheduled callbacks at the requested rate; the joint angles follow a scripted
 * motion; every torque written is logged for the test to read back; the test can inject HD
 * errors, a missing calibration and a communication loss. Functions named stub_* are the
 * test's controls and exist only here.
 *
 * The position it reports is the paper's forward kinematics (eq. 2) written again in C, in mm:
 * an independent check of the driver's angle mapping.
 *
 * A test driving the CLI (another process) sets the script through the environment:
 * HDSTUB_MOTION="q1 q2 q3 a1 a2 a3 hz" (HDSTUB_MOTION_1 for the second device only, ...),
 * HDSTUB_ERROR="frame code" and HDSTUB_COMM_LOSS=frame (the first device's), HDSTUB_CALIBRATION=code.
 *
 * Several devices: each hdInitDevice opens one more by its name and makes it current; the get
 * and set calls are the current device's, and a frame must be the current device's own.
 */
#include <math.h>
#include <pthread.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

typedef unsigned int HHD;
typedef unsigned int HDenum;
typedef unsigned int HDerror;
typedef unsigned int HDCallbackCode;
typedef unsigned char HDboolean;
typedef unsigned long HDulong;
typedef unsigned long HDSchedulerHandle;
typedef unsigned short HDushort;
typedef int HDint;
typedef double HDdouble;
typedef const char *HDstring;
typedef HDCallbackCode (*HDSchedulerCallback)(void *pUserData);
typedef struct {
    HDerror errorCode;
    int internalErrorCode;
    HHD hHD;
} HDErrorInfo;

#define HD_SUCCESS 0x0000
#define HD_INVALID_ENUM 0x0100
#define HD_INVALID_OPERATION 0x0102
#define HD_ILLEGAL_BEGIN 0x0400
#define HD_ILLEGAL_END 0x0401
#define HD_COMM_ERROR 0x0302
#define HD_INVALID_HANDLE 0xFFFFFFFFu
#define HD_CALLBACK_DONE 0
#define HD_CALLBACK_CONTINUE 1
#define HD_FORCE_OUTPUT 0x4000
#define HD_CURRENT_BUTTONS 0x2000
#define HD_CURRENT_POSITION 0x2050
#define HD_CURRENT_TRANSFORM 0x2052
#define HD_CURRENT_JOINT_ANGLES 0x2100
#define HD_CURRENT_GIMBAL_ANGLES 0x2150
#define HD_UPDATE_RATE 0x2600
#define HD_NOMINAL_MAX_STIFFNESS 0x2602
#define HD_NOMINAL_MAX_FORCE 0x2603
#define HD_NOMINAL_MAX_CONTINUOUS_FORCE 0x2604
#define HD_NOMINAL_MAX_DAMPING 0x2609
#define HD_CURRENT_JOINT_TORQUE 0x2703
#define HD_DEVICE_MODEL_TYPE 0x2501
#define HD_DEVICE_SERIAL_NUMBER 0x2504
#define HD_CALIBRATION_OK 0x5000

#define MAX_CALLBACKS 8
#define MAX_DEVICES 4
#define LOG_SIZE (1 << 16)
#define HD_DEVICE_ALREADY_INITIATED 0x0301

static const double L1 = 0.135, L2 = 0.135, L3 = 0.025, A = 0.035;

static pthread_mutex_t lock = PTHREAD_MUTEX_INITIALIZER;
static pthread_t scheduler;
static volatile int running = 0;
static HDulong rate = 1000;
static HDSchedulerCallback callbacks[MAX_CALLBACKS];
static void *user_data[MAX_CALLBACKS];
static HDenum calibration = HD_CALIBRATION_OK;
static const double nominal_default[4] = {3.3, 0.88, 1.26, 0.005}; /* N, N, N/mm, N s/mm */

/* One device: its script, the test's controls of it, its state and its log. Handles are
 * 1 + the index. */
typedef struct {
    int initialised, force_enabled, in_frame;
    char name[64];
    double q0[3], amp[3], freq, gimbal[3], nominal[4];
    int buttons;
    long error_frame, comm_loss_frame;
    HDerror error_code;
    double q[3];
    double torque_log[LOG_SIZE][3];
    long torque_frame[LOG_SIZE];
    long n_torques;
} Device;

static Device devices[MAX_DEVICES];
static int current = -1; /* the current device's index (hdMakeCurrentDevice, hdInitDevice) */
static int control = 0;  /* the device the stub_* controls address (stub_select) */

/* State of the scheduler and HD's error stack. */
static long frame = 0;
static HDErrorInfo errors[16];
static int n_errors = 0;
static double callback_t[LOG_SIZE];
static long n_calls = 0;

static double now_s(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

static void push_error(HDerror code) {
    HDErrorInfo e = {code, -(int)code, (HHD)(current + 1)};
    if (n_errors < 16) errors[n_errors++] = e;
}

static Device *current_device(void) {
    if (current < 0 || !devices[current].initialised) {
        push_error(HD_INVALID_OPERATION);
        return NULL;
    }
    return &devices[current];
}

static void *scheduler_main(void *arg) {
    (void)arg;
    struct timespec next;
    clock_gettime(CLOCK_MONOTONIC, &next);
    double t0 = now_s();
    while (running) {
        long period_ns = (long)(1e9 / (double)rate);
        next.tv_nsec += period_ns;
        while (next.tv_nsec >= 1000000000L) {
            next.tv_nsec -= 1000000000L;
            next.tv_sec += 1;
        }
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &next, NULL);
        double t = now_s() - t0;
        for (int k = 0; k < MAX_DEVICES; k++) {
            Device *d = &devices[k];
            if (d->comm_loss_frame < 0 || frame < d->comm_loss_frame)
                for (int i = 0; i < 3; i++) d->q[i] = d->q0[i] + d->amp[i] * sin(2.0 * M_PI * d->freq * t);
        }
        if (n_calls < LOG_SIZE) callback_t[n_calls++] = now_s();
        for (int i = 0; i < MAX_CALLBACKS; i++) {
            HDSchedulerCallback cb = callbacks[i];
            if (cb && cb(user_data[i]) == HD_CALLBACK_DONE) callbacks[i] = NULL;
        }
        frame++;
    }
    return NULL;
}

/* ---- hdDevice.h ------------------------------------------------------------------------ */

/* Opens a device by name and makes it current; a name already open is refused, as HD does. */
HHD hdInitDevice(HDstring name) {
    const char *given = name ? name : "";
    int free_slot = -1;
    for (int k = MAX_DEVICES - 1; k >= 0; k--) {
        if (devices[k].initialised && strcmp(devices[k].name, given) == 0) {
            push_error(HD_DEVICE_ALREADY_INITIATED);
            return HD_INVALID_HANDLE;
        }
        if (!devices[k].initialised) free_slot = k;
    }
    if (free_slot < 0) return HD_INVALID_HANDLE;
    Device *d = &devices[free_slot];
    strncpy(d->name, given, sizeof d->name - 1);
    d->initialised = 1;
    current = free_slot;
    return (HHD)(free_slot + 1);
}
void hdMakeCurrentDevice(HHD h) {
    if (h >= 1 && h <= MAX_DEVICES && devices[h - 1].initialised) current = (int)h - 1;
    else push_error(HD_INVALID_OPERATION);
}
void hdDisableDevice(HHD h) {
    if (h < 1 || h > MAX_DEVICES) return;
    devices[h - 1].initialised = 0;
    devices[h - 1].force_enabled = 0;
    if (current == (int)h - 1) current = -1;
}
void hdEnable(HDenum cap) {
    Device *d = current_device();
    if (d && cap == HD_FORCE_OUTPUT) d->force_enabled = 1;
}
void hdDisable(HDenum cap) {
    Device *d = current_device();
    if (d && cap == HD_FORCE_OUTPUT) d->force_enabled = 0;
}
HDboolean hdIsEnabled(HDenum cap) {
    Device *d = current_device();
    return d && cap == HD_FORCE_OUTPUT && d->force_enabled;
}

/* A frame is the current device's: one begun for another is an error (the driver makes each
 * device current before its frame). */
void hdBeginFrame(HHD h) {
    Device *d = current_device();
    if (!d || (int)h - 1 != current) {
        push_error(HD_INVALID_OPERATION);
        return;
    }
    if (d->in_frame) push_error(HD_ILLEGAL_BEGIN);
    d->in_frame = 1;
    if (frame == d->error_frame) push_error(d->error_code);
    if (d->comm_loss_frame >= 0 && frame >= d->comm_loss_frame) push_error(HD_COMM_ERROR);
}
void hdEndFrame(HHD h) {
    Device *d = current_device();
    if (!d || (int)h - 1 != current) {
        push_error(HD_INVALID_OPERATION);
        return;
    }
    if (!d->in_frame) push_error(HD_ILLEGAL_END);
    d->in_frame = 0;
}

static void position_mm(const double *q, double *p) {
    double s1 = sin(q[0]), c1 = cos(q[0]), s2 = sin(q[1]), c2 = cos(q[1]), s3 = sin(q[2]), c3 = cos(q[2]);
    double reach = L1 * c2 + L2 * s3;
    p[0] = -1000.0 * s1 * reach;
    p[1] = 1000.0 * (L3 - L2 * c3 + L1 * s2);
    p[2] = 1000.0 * (-(L1 + A) + c1 * reach);
}

/* Column-major 4x4: the stylus rotation Rz(g3) Rx(g2) Ry(g1), the tip translation in mm. */
static void transform(const Device *d, double *m) {
    double a = d->gimbal[0], b = d->gimbal[1], c = d->gimbal[2];
    double ry[9] = {cos(a), 0, -sin(a), 0, 1, 0, sin(a), 0, cos(a)};
    double rx[9] = {1, 0, 0, 0, cos(b), sin(b), 0, -sin(b), cos(b)};
    double rz[9] = {cos(c), sin(c), 0, -sin(c), cos(c), 0, 0, 0, 1};
    double t[9], r[9];
    /* column-major products: r = rz * rx * ry */
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) {
            t[j * 3 + i] = 0;
            for (int k = 0; k < 3; k++) t[j * 3 + i] += rx[k * 3 + i] * ry[j * 3 + k];
        }
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) {
            r[j * 3 + i] = 0;
            for (int k = 0; k < 3; k++) r[j * 3 + i] += rz[k * 3 + i] * t[j * 3 + k];
        }
    memset(m, 0, 16 * sizeof *m);
    for (int j = 0; j < 3; j++)
        for (int i = 0; i < 3; i++) m[j * 4 + i] = r[j * 3 + i];
    position_mm(d->q, m + 12);
    m[15] = 1.0;
}

void hdGetDoublev(HDenum pname, HDdouble *v) {
    Device *d = current_device();
    if (!d) return;
    switch (pname) {
    case HD_CURRENT_JOINT_ANGLES: memcpy(v, d->q, 3 * sizeof *v); break;
    case HD_CURRENT_GIMBAL_ANGLES: memcpy(v, d->gimbal, 3 * sizeof *v); break;
    case HD_CURRENT_POSITION: position_mm(d->q, v); break;
    case HD_CURRENT_TRANSFORM: transform(d, v); break;
    case HD_NOMINAL_MAX_FORCE: v[0] = d->nominal[0]; break;
    case HD_NOMINAL_MAX_CONTINUOUS_FORCE: v[0] = d->nominal[1]; break;
    case HD_NOMINAL_MAX_STIFFNESS: v[0] = d->nominal[2]; break;
    case HD_NOMINAL_MAX_DAMPING: v[0] = d->nominal[3]; break;
    default: push_error(HD_INVALID_ENUM);
    }
}
void hdGetIntegerv(HDenum pname, HDint *v) {
    Device *d = current_device();
    if (!d) return;
    switch (pname) {
    case HD_CURRENT_BUTTONS: v[0] = d->buttons; break;
    case HD_UPDATE_RATE: v[0] = (HDint)rate; break;
    default: push_error(HD_INVALID_ENUM);
    }
}
void hdSetDoublev(HDenum pname, const HDdouble *v) {
    Device *d = current_device();
    if (!d) return;
    if (pname != HD_CURRENT_JOINT_TORQUE) {
        push_error(HD_INVALID_ENUM);
        return;
    }
    if (!d->in_frame) push_error(HD_INVALID_OPERATION);
    pthread_mutex_lock(&lock);
    long i = d->n_torques % LOG_SIZE;
    memcpy(d->torque_log[i], v, 3 * sizeof *v);
    d->torque_frame[i] = frame;
    d->n_torques++;
    pthread_mutex_unlock(&lock);
}
HDstring hdGetString(HDenum pname) {
    static const char *serials[MAX_DEVICES] = {"STUB-0001", "STUB-0002", "STUB-0003", "STUB-0004"};
    if (pname == HD_DEVICE_MODEL_TYPE) return "PHANTOM Omni (stand-in)";
    if (pname == HD_DEVICE_SERIAL_NUMBER && current >= 0) return serials[current];
    push_error(HD_INVALID_ENUM);
    return "";
}
HDErrorInfo hdGetError(void) {
    HDErrorInfo e = {HD_SUCCESS, 0, (HHD)(current + 1)};
    if (n_errors > 0) e = errors[--n_errors];
    return e;
}
HDstring hdGetErrorString(HDerror code) { return code == HD_SUCCESS ? "no error" : "stand-in error"; }
HDenum hdCheckCalibration(void) { return calibration; }

/* ---- hdScheduler.h --------------------------------------------------------------------- */

void hdSetSchedulerRate(HDulong r) { rate = r; }
void hdStartScheduler(void) {
    if (running) return;
    running = 1;
    pthread_create(&scheduler, NULL, scheduler_main, NULL);
}
void hdStopScheduler(void) {
    if (!running) return;
    running = 0;
    pthread_join(scheduler, NULL);
}
HDSchedulerHandle hdScheduleAsynchronous(HDSchedulerCallback cb, void *data, HDushort priority) {
    (void)priority;
    for (int i = 0; i < MAX_CALLBACKS; i++)
        if (!callbacks[i]) {
            user_data[i] = data;
            callbacks[i] = cb;
            return (HDSchedulerHandle)(i + 1);
        }
    return 0;
}
void hdUnschedule(HDSchedulerHandle h) {
    if (h >= 1 && h <= MAX_CALLBACKS) callbacks[h - 1] = NULL;
}

/* ---- the test's controls ---------------------------------------------------------------- */

/* The device the other controls address, by index (0: the first opened; the default). */
void stub_select(int k) { control = k; }
void stub_set_motion(const double *centre, const double *amplitude, double hz) {
    Device *d = &devices[control];
    memcpy(d->q0, centre, sizeof d->q0);
    memcpy(d->amp, amplitude, sizeof d->amp);
    d->freq = hz;
    memcpy(d->q, d->q0, sizeof d->q);
}
void stub_set_gimbal(const double *g) { memcpy(devices[control].gimbal, g, sizeof devices[control].gimbal); }
void stub_set_buttons(int b) { devices[control].buttons = b; }
void stub_set_calibration(HDenum c) { calibration = c; }
void stub_set_nominal(const double *v) { memcpy(devices[control].nominal, v, sizeof devices[control].nominal); }
void stub_inject_error(long at_frame, HDerror code) {
    devices[control].error_frame = at_frame;
    devices[control].error_code = code;
}
void stub_comm_loss(long at_frame) { devices[control].comm_loss_frame = at_frame; }
long stub_frame(void) { return frame; }
const char *stub_device_name(void) { return devices[control].name; }
int stub_force_enabled(void) { return devices[control].force_enabled; }
int stub_running(void) { return running; }
/* The torques written (mN m) to the selected device and their frames, oldest first; returns how
 * many were copied. */
long stub_torques(double *out, long *frames, long max) {
    Device *d = &devices[control];
    pthread_mutex_lock(&lock);
    long n = d->n_torques < LOG_SIZE ? d->n_torques : LOG_SIZE;
    if (n > max) n = max;
    long first = d->n_torques - n;
    for (long k = 0; k < n; k++) {
        long i = (first + k) % LOG_SIZE;
        memcpy(out + 3 * k, d->torque_log[i], 3 * sizeof *out);
        frames[k] = d->torque_frame[i];
    }
    pthread_mutex_unlock(&lock);
    return n;
}
/* When each scheduler tick began (CLOCK_MONOTONIC s); returns how many. */
long stub_tick_times(double *out, long max) {
    long n = n_calls < max ? n_calls : max;
    memcpy(out, callback_t, n * sizeof *out);
    return n;
}
/* Busy for ms milliseconds: called through ctypes.PyDLL it holds the GIL all along. */
void stub_busy_ms(double ms) {
    double end = now_s() + ms * 1e-3;
    while (now_s() < end) {
    }
}
void stub_reset(void) {
    hdStopScheduler();
    memset(callbacks, 0, sizeof callbacks);
    for (int k = 0; k < MAX_DEVICES; k++) {
        Device *d = &devices[k];
        d->initialised = d->force_enabled = d->in_frame = 0;
        d->n_torques = 0;
        d->error_frame = d->comm_loss_frame = -1;
        d->buttons = 0;
        memcpy(d->nominal, nominal_default, sizeof d->nominal);
    }
    current = -1;
    control = 0;
    frame = n_calls = 0;
    n_errors = 0;
    calibration = HD_CALIBRATION_OK;
    rate = 1000;
}

/* Every device's script: the defaults, then HDSTUB_MOTION for all and HDSTUB_MOTION_<k> for
 * device k. */
__attribute__((constructor)) static void from_environment(void) {
    const double q0[3] = {0.0, 0.3, -0.4}, gimbal[3] = {0.1, -0.2, 0.3};
    for (int k = 0; k < MAX_DEVICES; k++) {
        Device *d = &devices[k];
        memcpy(d->q0, q0, sizeof q0);
        memcpy(d->gimbal, gimbal, sizeof gimbal);
        memset(d->amp, 0, sizeof d->amp);
        d->freq = 0.5;
        d->error_frame = d->comm_loss_frame = -1;
        memcpy(d->nominal, nominal_default, sizeof d->nominal);
    }
    const char *v;
    for (int k = -1; k < MAX_DEVICES; k++) {
        char key[32];
        if (k < 0) snprintf(key, sizeof key, "HDSTUB_MOTION");
        else snprintf(key, sizeof key, "HDSTUB_MOTION_%d", k);
        if (!(v = getenv(key))) continue;
        for (int j = (k < 0 ? 0 : k); j < (k < 0 ? MAX_DEVICES : k + 1); j++) {
            Device *d = &devices[j];
            sscanf(v, "%lf %lf %lf %lf %lf %lf %lf", &d->q0[0], &d->q0[1], &d->q0[2], &d->amp[0], &d->amp[1], &d->amp[2], &d->freq);
        }
    }
    if ((v = getenv("HDSTUB_ERROR"))) sscanf(v, "%ld %u", &devices[0].error_frame, &devices[0].error_code);
    if ((v = getenv("HDSTUB_COMM_LOSS"))) devices[0].comm_loss_frame = atol(v);
    if ((v = getenv("HDSTUB_CALIBRATION"))) calibration = (HDenum)strtoul(v, NULL, 0);
    for (int k = 0; k < MAX_DEVICES; k++) memcpy(devices[k].q, devices[k].q0, sizeof devices[k].q);
}
