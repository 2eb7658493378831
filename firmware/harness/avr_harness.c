/*
 * avr-harness: the sperling-arm firmware on an emulated ATmega328P (libsimavr), in real time.
 *
 *   avr-harness [-p plant_period_us] [-s seed] [-n noise_mv] [-x speed] [-b boot_ms] FIRMWARE.elf
 *
 * What it does:
 *   - loads the ELF into an ATmega328P at 16 MHz, AVcc = AREF = 5 V;
 *   - bridges UART0 to a pseudo-terminal of its own and prints the slave's path (no fixed
 *     symlink: parallel runs each get their own). Bytes from the host are fed to the chip at the
 *     baud rate the firmware set (UBRR0, U2X0), as a wire does; bytes from the chip leave at the
 *     pace simavr's UART model gives them;
 *   - behaves like an Uno's auto-reset: the chip is held in reset while no program has the
 *     port open; opening the port resets it, and it starts after a boot delay (the bootloader);
 *   - answers every ADC conversion of A0..A2 with the divider voltage the plant gave, plus
 *     Gaussian noise;
 *   - turns the plant's Hall-pulse counts into edges on D2, D3, D4 (spread over a plant period);
 *   - reads the motor outputs back (PWM duty on D5, D6, D9 from the timer registers, direction
 *     on D7, D8, D12) and reports them to the plant every plant period of emulated time, and
 *     within a time slice (0.5 ms) of any change;
 *   - throttles the emulation to real time (x speed), and never runs more than
 *     PLANT_LAG_PERIODS plant periods ahead of the plant (a slow plant slows the chip down
 *     instead of starving it of Hall pulses, which the firmware would take for a stall);
 *   - or runs free (speed 0) in lockstep with the plant: at every S line the chip stops until
 *     the plant's answer to it has come, so the plant's update always takes effect at the
 *     chip time it is for, and the Hall edges and the ADC's millivolts the chip sees are the
 *     same whatever the host's speed (only the host's own bytes arrive when the host sends them).
 *
 * The control channel (the plant) is this program's stdin and stdout, one ASCII line per
 * message. Anything else (simavr's own messages) goes to stderr.
 *
 *   harness -> plant   PTY <path>                      once, first: the board's serial port
 *                      BOOT <t_us>                     the port opened: the chip was reset
 *                      HOLD <t_us>                     the port closed: the chip is held in reset
 *                      S <t_us> <d1> <d2> <d3>         motor drives at emulated time t_us:
 *                                                      -255..255, sign = direction pin
 *                      L <t_us>                        the chip received the end of a line
 *                      T <t_us> <wall_us> <rx> <tx> <dropped> <plant_wait_us> <slip_us>
 *                                                      once a second: emulated and wall time,
 *                                                      bytes in/out, bytes dropped, time spent
 *                                                      waiting for the plant, real time given up
 *                                                      when far behind
 *   plant -> harness   U <t_us> <p1> <p2> <p3> <mv1> <mv2> <mv3>   the plant at emulated time
 *                                                      t_us: Hall pulses so far (odometers, never
 *                                                      decreasing) and divider millivolts
 *                      Q                               quit
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <poll.h>
#include <pty.h>
#include <signal.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include <avr_adc.h>
#include <avr_ioport.h>
#include <avr_uart.h>
#include <sim_avr.h>
#include <sim_elf.h>

#define F_CPU 16000000u
#define N_MOTORS 3
#define N_SENSORS 3
#define SLICE_US 500            /* emulated time run between I/O checks */
#define MIN_HALF_PULSE_US 50    /* shortest Hall level the plant generates */
#define TX_CAP (1u << 20)       /* chip -> host bytes held while the host does not read */
#define RX_CAP (1u << 16)       /* host -> chip bytes waiting for the wire */
#define CTL_OUT_CAP (1u << 16)
#define MAX_LAG_US 500000       /* behind real time by more: forget the debt, do not burst */
#define PLANT_LAG_PERIODS 4     /* the chip waits for a plant this many periods behind */

/* ATmega328P data-space addresses (avr/iom328p.h + 0x20). */
enum {
	PINB = 0x23, DDRB = 0x24, PORTB = 0x25,
	PIND = 0x29, DDRD = 0x2A, PORTD = 0x2B,
	TCCR0A = 0x44, OCR0A = 0x47, OCR0B = 0x48,
	TCCR1A = 0x80, OCR1AL = 0x88,
	UCSR0A = 0xC0, UCSR0B = 0xC1, UBRR0L = 0xC4, UBRR0H = 0xC5,
};

typedef struct {
	uint8_t tccr, com_bit, ocr;     /* timer compare output: PWM when com_bit is set */
	uint8_t pwm_ddr, pwm_port, pwm_bit;
	uint8_t dir_ddr, dir_port, dir_bit;
	char enc_port;
	uint8_t enc_pin;
} motor_pins_t;

/* PWM D5 (OC0B), D6 (OC0A), D9 (OC1A); direction D7, D8, D12; Hall D2, D3, D4. */
static const motor_pins_t PINS[N_MOTORS] = {
	{TCCR0A, 0x20, OCR0B, DDRD, PORTD, 0x20, DDRD, PORTD, 0x80, 'D', 2},
	{TCCR0A, 0x80, OCR0A, DDRD, PORTD, 0x40, DDRB, PORTB, 0x01, 'D', 3},
	{TCCR1A, 0x80, OCR1AL, DDRB, PORTB, 0x02, DDRB, PORTB, 0x10, 'D', 4},
};

typedef struct {
	avr_irq_t *irq;
	uint64_t target_half;   /* Hall levels to reach: 2 x pulses */
	uint64_t done_half;
	avr_cycle_count_t interval;
	int level;
	int active;
} encoder_t;

typedef struct {
	uint8_t *data;
	size_t len, cap;
} buffer_t;

static avr_t *avr;
static encoder_t encoders[N_MOTORS];
static double sensor_mv[N_SENSORS];
static uint64_t plant_t_us;     /* emulated time of the plant's last update */
static int lockstep;            /* speed 0: the chip waits at every S line for its U answer */
static int await_plant;         /* lockstep: an S line is out, its U has not come yet */
static uint64_t await_t_us;     /* lockstep: the emulated time of that S line */
static double noise_mv = 2.44;  /* 0.5 LSB rms */
static uint32_t plant_period_us = 10000;
static double speed = 1.0;
static uint32_t boot_ms = 250;
static uint64_t rng_state = 0x9E3779B97F4A7C15ull;

static avr_irq_t *uart_input;
static avr_irq_t *adc_irqs;
static int uart_xoff;
static buffer_t tx_buf, rx_buf, ctl_out;
static uint64_t bytes_rx, bytes_tx, bytes_dropped;
static uint64_t plant_wait_us, slip_us;  /* time spent waiting for the plant; real time given up */
static int master_fd = -1;
static int ctl_fd = -1;
static int quit;

/* Emulated time (us): accumulated over run segments (a reset restarts the chip's cycles). */
static uint64_t emu_base_us;
static avr_cycle_count_t cycle_base;

static uint64_t emu_us(void)
{
	return emu_base_us + (avr->cycle - cycle_base) / (F_CPU / 1000000u);
}

static uint64_t wall_us(void)
{
	struct timespec ts;
	clock_gettime(CLOCK_MONOTONIC, &ts);
	return (uint64_t)ts.tv_sec * 1000000u + (uint64_t)ts.tv_nsec / 1000u;
}

static void die(const char *fmt, ...)
{
	va_list ap;
	va_start(ap, fmt);
	fprintf(stderr, "avr-harness: ");
	vfprintf(stderr, fmt, ap);
	fprintf(stderr, "\n");
	va_end(ap);
	exit(2);
}

/* The chip sleeps between interrupts: no real sleeping here, the throttle keeps real time. */
static void no_sleep(struct avr_t *a, avr_cycle_count_t how_long)
{
	(void)a; (void)how_long;
}

static void logger(struct avr_t *a, const int level, const char *fmt, va_list ap)
{
	(void)a;
	if (level <= LOG_WARNING)
		vfprintf(stderr, fmt, ap);
}

/* --- buffers ---------------------------------------------------------------------------- */
static int buf_put(buffer_t *b, const uint8_t *data, size_t n)
{
	if (b->len + n > b->cap)
		return -1;
	memcpy(b->data + b->len, data, n);
	b->len += n;
	return 0;
}

static void buf_drop(buffer_t *b, size_t n)
{
	memmove(b->data, b->data + n, b->len - n);
	b->len -= n;
}

static void buf_init(buffer_t *b, size_t cap)
{
	b->data = malloc(cap);
	b->cap = cap;
	b->len = 0;
	if (!b->data)
		die("out of memory");
}

static void ctl_printf(const char *fmt, ...)
{
	char line[256];
	va_list ap;
	va_start(ap, fmt);
	int n = vsnprintf(line, sizeof line, fmt, ap);
	va_end(ap);
	if (n > 0 && buf_put(&ctl_out, (uint8_t *)line, (size_t)n) != 0) {
		/* the plant is not reading: drop the message (state lines are snapshots) */
	}
}

static void flush_fd(int fd, buffer_t *b)
{
	while (b->len) {
		ssize_t n = write(fd, b->data, b->len);
		if (n <= 0)
			return;
		buf_drop(b, (size_t)n);
	}
}

/* --- random noise ----------------------------------------------------------------------- */
static double uniform(void)
{
	rng_state ^= rng_state << 13;
	rng_state ^= rng_state >> 7;
	rng_state ^= rng_state << 17;
	return ((rng_state >> 11) + 0.5) * (1.0 / 9007199254740992.0);
}

static double gaussian(void)
{
	return sqrt(-2.0 * log(uniform())) * cos(2.0 * M_PI * uniform());
}

/* --- UART ------------------------------------------------------------------------------- */
static void uart_out_hook(struct avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq; (void)param;
	uint8_t byte = (uint8_t)value;
	if (buf_put(&tx_buf, &byte, 1) == 0)
		bytes_tx++;
	else
		bytes_dropped++;
}

static void uart_xoff_hook(struct avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq; (void)param;
	uart_xoff = value != 0;
}

static void uart_xon_hook(struct avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq; (void)param;
	if (value)
		uart_xoff = 0;
}

/* One byte's time on the wire at the baud rate the firmware set (8N1: 10 bits). */
static avr_cycle_count_t byte_cycles(void)
{
	uint32_t ubrr = avr->data[UBRR0L] | ((uint32_t)(avr->data[UBRR0H] & 0x0F) << 8);
	uint32_t divider = (avr->data[UCSR0A] & 0x02) ? 8 : 16;  /* U2X0 */
	return (avr_cycle_count_t)10 * divider * (ubrr + 1);
}

static avr_cycle_count_t rx_feed(struct avr_t *a, avr_cycle_count_t when, void *param)
{
	(void)a; (void)param;
	if (!rx_buf.len)
		return 0;
	if (!(avr->data[UCSR0B] & 0x10)) {  /* RXEN0 off: the chip is not listening (booting) */
		bytes_dropped += rx_buf.len;
		rx_buf.len = 0;
		return 0;
	}
	if (!uart_xoff) {
		uint8_t byte = rx_buf.data[0];
		avr_raise_irq(uart_input, byte);
		buf_drop(&rx_buf, 1);
		bytes_rx++;
		if (byte == '\n')
			ctl_printf("L %llu\n", (unsigned long long)emu_us());
	}
	return rx_buf.len ? when + byte_cycles() : 0;
}

static void rx_kick(void)
{
	if (rx_buf.len && avr_cycle_timer_status(avr, rx_feed, NULL) == 0)
		avr_cycle_timer_register(avr, byte_cycles(), rx_feed, NULL);
}

/* --- ADC -------------------------------------------------------------------------------- */
static void adc_trigger_hook(struct avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq; (void)param;
	union {
		avr_adc_mux_t mux;
		uint32_t v;
	} e = {.v = value};
	if (e.mux.kind != ADC_MUX_SINGLE || e.mux.src >= N_SENSORS)
		return;
	double mv = sensor_mv[e.mux.src] + (noise_mv > 0 ? noise_mv * gaussian() : 0.0);
	if (mv < 0)
		mv = 0;
	if (mv > 5000)
		mv = 5000;
	avr_raise_irq(adc_irqs + ADC_IRQ_ADC0 + e.mux.src, (uint32_t)lround(mv));
}

/* --- encoders --------------------------------------------------------------------------- */
static avr_cycle_count_t encoder_edge(struct avr_t *a, avr_cycle_count_t when, void *param)
{
	(void)a;
	encoder_t *e = param;
	if (e->done_half >= e->target_half) {
		e->active = 0;
		return 0;
	}
	e->level ^= 1;
	avr_raise_irq(e->irq, (uint32_t)e->level);
	e->done_half++;
	if (e->done_half >= e->target_half) {
		e->active = 0;
		return 0;
	}
	return when + e->interval;
}

static void encoder_schedule(encoder_t *e)
{
	if (e->done_half >= e->target_half)
		return;
	uint64_t pending = e->target_half - e->done_half;
	avr_cycle_count_t period = (avr_cycle_count_t)plant_period_us * (F_CPU / 1000000u);
	avr_cycle_count_t interval = period / pending;
	avr_cycle_count_t shortest = (avr_cycle_count_t)MIN_HALF_PULSE_US * (F_CPU / 1000000u);
	e->interval = interval < shortest ? shortest : interval;
	if (!e->active) {
		e->active = 1;
		avr_cycle_timer_register(avr, e->interval, encoder_edge, e);
	}
}

/* --- motors ----------------------------------------------------------------------------- */
static int motor_drive(int m)
{
	const motor_pins_t *p = &PINS[m];
	uint8_t *d = avr->data;
	int level;
	if (!(d[p->pwm_ddr] & p->pwm_bit))
		level = 0;  /* an input (reset): the driver sees no signal */
	else if (d[p->tccr] & p->com_bit)
		level = d[p->ocr];  /* hardware PWM: duty OCR / 255 */
	else
		level = (d[p->pwm_port] & p->pwm_bit) ? 255 : 0;
	int dir_high = (d[p->dir_ddr] & p->dir_bit) && (d[p->dir_port] & p->dir_bit);
#if SOFTLAB_MOTOR_DRIVER == 1
	/* Algorithm 1's bridge: the motor sees PWM - DIR (255 when the direction pin is high). */
	return level - (dir_high ? 255 : 0);
#else
	/* sign-magnitude: PWM is the magnitude, the direction pin high drives forward */
	return dir_high ? level : -level;
#endif
}

static int reported_drive[N_MOTORS];

static void report_drives(void)
{
	for (int i = 0; i < N_MOTORS; i++)
		reported_drive[i] = motor_drive(i);
	if (ctl_out.len < ctl_out.cap / 2) {
		ctl_printf("S %llu %d %d %d\n", (unsigned long long)emu_us(), reported_drive[0],
		           reported_drive[1], reported_drive[2]);
		if (lockstep) {
			await_plant = 1;
			await_t_us = emu_us();
		}
	}
}

/* Every plant period; and at once (see the main loop) when a drive changes. */
static avr_cycle_count_t plant_tick(struct avr_t *a, avr_cycle_count_t when, void *param)
{
	(void)a; (void)param;
	report_drives();
	return when + (avr_cycle_count_t)plant_period_us * (F_CPU / 1000000u);
}

static void report_drive_changes(void)
{
	for (int i = 0; i < N_MOTORS; i++) {
		if (motor_drive(i) != reported_drive[i]) {
			report_drives();
			return;
		}
	}
}

/* --- control channel -------------------------------------------------------------------- */
static void handle_ctl_line(char *line)
{
	if (line[0] == 'Q') {
		quit = 1;
	} else if (line[0] == 'U') {
		unsigned long long t_us, pulses[N_MOTORS];
		double mv[N_SENSORS];
		if (sscanf(line + 1, "%llu %llu %llu %llu %lf %lf %lf", &t_us, &pulses[0], &pulses[1],
		           &pulses[2], &mv[0], &mv[1], &mv[2]) != 7) {
			fprintf(stderr, "avr-harness: bad control line '%s'\n", line);
			return;
		}
		plant_t_us = t_us;
		if (t_us >= await_t_us)
			await_plant = 0;
		for (int i = 0; i < N_SENSORS; i++)
			sensor_mv[i] = mv[i];
		for (int i = 0; i < N_MOTORS; i++) {
			if (2 * pulses[i] > encoders[i].target_half)
				encoders[i].target_half = 2 * pulses[i];
		}
	} else if (line[0]) {
		fprintf(stderr, "avr-harness: unknown control line '%s'\n", line);
	}
}

static int read_ctl(int running)
{
	static char line[512];
	static size_t len;
	char chunk[4096];
	ssize_t n = read(ctl_fd, chunk, sizeof chunk);
	if (n == 0)
		return -1;  /* the plant went away */
	if (n < 0)
		return errno == EAGAIN ? 0 : -1;
	for (ssize_t i = 0; i < n; i++) {
		if (chunk[i] == '\n') {
			line[len] = 0;
			handle_ctl_line(line);
			len = 0;
		} else if (len < sizeof line - 1) {
			line[len++] = chunk[i];
		}
	}
	if (running) {
		for (int i = 0; i < N_MOTORS; i++)
			encoder_schedule(&encoders[i]);
	}
	return 0;
}

/* --- the chip --------------------------------------------------------------------------- */
static void chip_start(void)
{
	avr_reset(avr);
	avr->vcc = avr->avcc = avr->aref = 5000;
	cycle_base = avr->cycle;
	uart_xoff = 0;
	for (int i = 0; i < N_MOTORS; i++) {
		encoders[i].active = 0;  /* the reset dropped every cycle timer */
		avr_raise_irq(encoders[i].irq, (uint32_t)encoders[i].level);
		encoder_schedule(&encoders[i]);
	}
	avr_cycle_timer_register(avr, 1, plant_tick, NULL);
}

static void chip_hold(void)
{
	emu_base_us = emu_us();
	cycle_base = avr->cycle;
	ctl_printf("S %llu 0 0 0\n", (unsigned long long)emu_base_us);  /* pins float: motors off */
	ctl_printf("HOLD %llu\n", (unsigned long long)emu_base_us);
}

static int port_closed(void)
{
	struct pollfd p = {.fd = master_fd, .events = POLLIN};
	if (poll(&p, 1, 0) < 0)
		return 0;
	return (p.revents & POLLHUP) != 0;
}

static void usage(void)
{
	fprintf(stderr, "usage: avr-harness [-p plant_period_us] [-s seed] [-n noise_mv] "
	                "[-x speed] [-b boot_ms] FIRMWARE.elf\n");
	exit(2);
}

int main(int argc, char **argv)
{
	int opt;
	while ((opt = getopt(argc, argv, "p:s:n:x:b:")) != -1) {
		switch (opt) {
		case 'p': plant_period_us = (uint32_t)strtoul(optarg, NULL, 10); break;
		case 's': rng_state ^= strtoull(optarg, NULL, 10) * 0xBF58476D1CE4E5B9ull; break;
		case 'n': noise_mv = strtod(optarg, NULL); break;
		case 'x': speed = strtod(optarg, NULL); break;
		case 'b': boot_ms = (uint32_t)strtoul(optarg, NULL, 10); break;
		default: usage();
		}
	}
	if (optind != argc - 1 || plant_period_us < 100)
		usage();
	lockstep = speed <= 0;
	if (!rng_state)
		rng_state = 1;
	signal(SIGPIPE, SIG_IGN);

	/* The control channel keeps the real stdout; stray printf output goes to stderr. */
	int ctl_out_fd = dup(STDOUT_FILENO);
	dup2(STDERR_FILENO, STDOUT_FILENO);
	ctl_fd = STDIN_FILENO;
	fcntl(ctl_fd, F_SETFL, fcntl(ctl_fd, F_GETFL) | O_NONBLOCK);
	avr_global_logger_set(logger);

	elf_firmware_t fw;
	memset(&fw, 0, sizeof fw);
	if (elf_read_firmware(argv[optind], &fw) != 0)
		die("cannot read firmware '%s'", argv[optind]);
	avr = avr_make_mcu_by_name("atmega328p");
	if (!avr)
		die("libsimavr has no atmega328p");
	avr_init(avr);
	avr_load_firmware(avr, &fw);
	avr->frequency = F_CPU;
	avr->vcc = avr->avcc = avr->aref = 5000;
	avr->log = LOG_WARNING;
	avr->sleep = no_sleep;

	buf_init(&tx_buf, TX_CAP);
	buf_init(&rx_buf, RX_CAP);
	buf_init(&ctl_out, CTL_OUT_CAP);

	/* UART0 <-> our own pseudo-terminal. */
	uint32_t flags = 0;
	avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
	flags &= ~(uint32_t)(AVR_UART_FLAG_STDIO | AVR_UART_FLAG_POOL_SLEEP);
	avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
	uart_input = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT),
	                        uart_out_hook, NULL);
	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF),
	                        uart_xoff_hook, NULL);
	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON),
	                        uart_xon_hook, NULL);

	adc_irqs = avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, 0);
	avr_irq_register_notify(adc_irqs + ADC_IRQ_OUT_TRIGGER, adc_trigger_hook, NULL);
	for (int i = 0; i < N_MOTORS; i++) {
		encoders[i].irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(PINS[i].enc_port),
		                                PINS[i].enc_pin);
		encoders[i].level = 1;  /* open-collector Hall output, pulled up: idles high */
	}

	int slave_fd;
	char slave_name[128];
	if (openpty(&master_fd, &slave_fd, slave_name, NULL, NULL) < 0)
		die("cannot create a pseudo-terminal: %s", strerror(errno));
	struct termios tio;
	tcgetattr(slave_fd, &tio);
	cfmakeraw(&tio);
	tcsetattr(slave_fd, TCSANOW, &tio);
	close(slave_fd);  /* POLLHUP on the master until a client opens the slave */
	fcntl(master_fd, F_SETFL, fcntl(master_fd, F_GETFL) | O_NONBLOCK);

	ctl_printf("PTY %s\n", slave_name);
	flush_fd(ctl_out_fd, &ctl_out);
	fcntl(ctl_out_fd, F_SETFL, fcntl(ctl_out_fd, F_GETFL) | O_NONBLOCK);

	enum { WAITING, BOOTING, RUNNING } state = WAITING;
	uint64_t boot_at = 0, wall_ref = 0, emu_ref = 0, next_stats = 0, wall_start = 0;
	uint8_t chunk[4096];

	while (!quit) {
		uint64_t now = wall_us();
		if (state != RUNNING) {
			if (read_ctl(0) < 0)
				break;
			flush_fd(ctl_out_fd, &ctl_out);
			if (port_closed()) {
				state = WAITING;
				usleep(10000);
				continue;
			}
			if (state == WAITING) {  /* a client opened the port: reset, then boot */
				state = BOOTING;
				boot_at = now + (uint64_t)boot_ms * 1000u;
				tx_buf.len = rx_buf.len = 0;
				while (read(master_fd, chunk, sizeof chunk) > 0) {}
			}
			if (now < boot_at) {
				usleep(2000);
				continue;
			}
			chip_start();
			ctl_printf("BOOT %llu\n", (unsigned long long)emu_us());
			state = RUNNING;
			wall_ref = now;
			emu_ref = emu_us();
			next_stats = now + 1000000u;
			wall_start = now;
		}

		/* Run the chip up to real time (x speed), a slice at a time. */
		uint64_t emu = emu_us() - emu_ref;
		double wall_elapsed = (double)(now - wall_ref);
		int plant_behind = lockstep
			? await_plant
			: emu_us() > plant_t_us + (uint64_t)PLANT_LAG_PERIODS * plant_period_us;
		if (plant_behind) {
			/* Wait for the plant (it answers every S line): the chip must not run on without it. */
			struct pollfd fds[2] = {{.fd = master_fd, .events = POLLIN},
			                        {.fd = ctl_fd, .events = POLLIN}};
			poll(fds, 2, 5);
			plant_wait_us += wall_us() - now;
		} else if (speed <= 0 || (double)emu <= wall_elapsed * speed) {
			avr_cycle_count_t end = avr->cycle + (avr_cycle_count_t)SLICE_US * (F_CPU / 1000000u);
			while (avr->cycle < end && !await_plant) {
				int s = avr_run(avr);
				if (s == cpu_Done || s == cpu_Crashed) {
					fprintf(stderr, "avr-harness: the chip %s at %llu us\n",
					        s == cpu_Done ? "stopped" : "crashed", (unsigned long long)emu_us());
					quit = 1;
					break;
				}
			}
			report_drive_changes();
			if (speed > 0 && wall_elapsed * speed - (double)emu > MAX_LAG_US) {
				/* far behind (a loaded machine): carry on from now instead of bursting */
				slip_us += (uint64_t)(wall_elapsed * speed - (double)emu);
				wall_ref = now;
				emu_ref = emu_us();
			}
		} else {
			/* Ahead of real time: sleep until due, or until input arrives. */
			double ahead_us = ((double)emu - wall_elapsed * speed) / speed;
			struct pollfd fds[2] = {{.fd = master_fd, .events = POLLIN},
			                        {.fd = ctl_fd, .events = POLLIN}};
			struct timespec ts = {0, (long)(ahead_us * 1000.0)};
			if (ts.tv_nsec >= 1000000000L)
				ts.tv_nsec = 999999999L;
			ppoll(fds, 2, &ts, NULL);
		}

		/* I/O: host <-> chip, plant <-> harness. */
		ssize_t n;
		while ((n = read(master_fd, chunk, sizeof chunk)) > 0) {
			if (buf_put(&rx_buf, chunk, (size_t)n) != 0)
				bytes_dropped += (uint64_t)n;
		}
		if (n < 0 && errno == EIO) {  /* the client closed the port */
			state = WAITING;
			chip_hold();
			continue;
		}
		rx_kick();
		flush_fd(master_fd, &tx_buf);
		if (read_ctl(1) < 0)
			break;
		if (now >= next_stats) {
			next_stats += 1000000u;
			ctl_printf("T %llu %llu %llu %llu %llu %llu %llu\n", (unsigned long long)emu_us(),
			           (unsigned long long)(now - wall_start), (unsigned long long)bytes_rx,
			           (unsigned long long)bytes_tx, (unsigned long long)bytes_dropped,
			           (unsigned long long)plant_wait_us, (unsigned long long)slip_us);
		}
		flush_fd(ctl_out_fd, &ctl_out);
	}
	close(master_fd);
	return 0;
}
