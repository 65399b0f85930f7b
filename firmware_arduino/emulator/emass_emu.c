/*
 * emass_emu: the E-MASS coil-driver board (Arduino Mega 2560) emulated on libsimavr 1.6, driven in lockstep
 * by a co-simulation driver (emass.sim_backend.emu) over a line-based control protocol.
 * Length: over 800 lines: one C program against libsimavr (board set-up, UART/pin/TWI responders, the
 * control protocol), kept in one file so that the emulator builds with a one-line Makefile rule.
 *
 * The board has no idea of coils, gates or magnets: it reports every change of the output level of every I/O
 * port (PORTx & DDRx) and every byte its UARTs send, and it applies input-pin levels and UART bytes at the
 * cycles the driver schedules. The driver maps pins to coils and gates from the firmware's pin map, so this
 * program stays pin-map agnostic.
 *
 * Control protocol (one ASCII line per command on the control channel, replies on the same channel):
 *   r CYCLE                    run until the cycle counter reaches CYCLE; replies with the events since the
 *                              last run, then "k CYCLE_NOW"
 *   i PORT MASK VALUE CYCLE    from CYCLE on, drive the input pins MASK of PORT (letter) to VALUE (hex)
 *   s UART HEXBYTES CYCLE      queue bytes for the receiver of UART (0..3) from CYCLE on (paced by the UART)
 *   m AX AY AZ T GX GY GZ      MPU-6050 measurement registers (signed decimal raw counts)
 *   m on | m off               IMU fitted (answers at 0x68) or absent (address NACKed)
 *   w ADDR                     count the cycles between successive executions of flash byte address ADDR (hex)
 *   f ADDR                     profile the function at ADDR: cycles from its entry to its return
 *   S                          statistics: "ws ADDR COUNT MIN MAX SUM" / "fs ..." lines, then "k CYCLE"
 *   c                          "k CYCLE" (current cycle)
 *   M ADDR LEN                 "mem HEX": LEN raw bytes of the data space from ADDR (hex), no side effects
 *   I ADDR                     "mem HEX": one I/O register read through simavr as the CPU would read it
 *                              (timer counters are computed on read); not for UDRn/TWDR (reading consumes)
 *   H on | H off               cycle profile by flash address; "H [N]" lists the N hottest "h ADDR CYCLES"
 *   q                          quit
 * Events: "p PORT VALUE CYCLE" (output level of a port changed), "u UART HEXBYTE CYCLE" (byte sent by the
 * firmware on a UART in pipe mode), "t ADDR RW REG CYCLE" (an I2C transaction started), "R CYCLE" (the MCU
 * reset: watchdog or jump to 0), "x STATE CYCLE" (the core stopped: sleeping with interrupts off, crashed).
 * Errors: "e MESSAGE" and the command is ignored.
 *
 * UART modes: pipe (bytes through the control protocol: deterministic), pty (prints its path), tcp:PORT (one
 * client on 127.0.0.1), none. Bytes from a pty or socket are injected at whatever cycle the emulation has
 * reached when they are read, so only pipe mode is cycle-deterministic.
 */
#define _GNU_SOURCE
#include <arpa/inet.h>
#include <errno.h>
#include <fcntl.h>
#include <getopt.h>
#include <netinet/in.h>
#include <poll.h>
#include <pty.h>
#include <signal.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <termios.h>
#include <unistd.h>

#include "avr_extint.h"
#include "avr_ioport.h"
#include "avr_twi.h"
#include "avr_uart.h"
#include "sim_avr.h"
#include "sim_elf.h"

#define EMU_PROTOCOL_VERSION 1
#define N_UARTS 4
#define MAX_SCHEDULED 4096
#define MAX_WATCH 16
#define UART_QUEUE_SIZE 65536
#define POLL_PERIOD_CYCLES 4000 /* 250 us at 16 MHz: pty/tcp input latency */
#define MPU_ADDRESS 0x68

/* ----------------------------------------------------------------- small utilities */

static void die(const char *fmt, ...) {
	va_list ap;
	va_start(ap, fmt);
	fprintf(stderr, "emass_emu: ");
	vfprintf(stderr, fmt, ap);
	fprintf(stderr, "\n");
	va_end(ap);
	exit(2);
}

/* Events collected during a run, sent in one write at its end. */
static char *out_buf;
static size_t out_len, out_cap;

static void out_printf(const char *fmt, ...) {
	for (;;) {
		va_list ap;
		va_start(ap, fmt);
		size_t room = out_cap - out_len;
		int n = vsnprintf(out_buf + out_len, room, fmt, ap);
		va_end(ap);
		if (n < 0) die("formatting an event failed");
		if ((size_t)n < room) {
			out_len += (size_t)n;
			return;
		}
		out_cap = out_cap * 2 + (size_t)n + 256;
		out_buf = realloc(out_buf, out_cap);
		if (!out_buf) die("out of memory for the event buffer");
	}
}

static FILE *ctl_in;
static int ctl_out_fd = 1;

static void out_flush(void) {
	size_t off = 0;
	while (off < out_len) {
		ssize_t n = write(ctl_out_fd, out_buf + off, out_len - off);
		if (n < 0) {
			if (errno == EINTR) continue;
			exit(0); /* the driver went away */
		}
		off += (size_t)n;
	}
	out_len = 0;
}

/* ----------------------------------------------------------------- the board */

static avr_t *avr;
static int stopped_reported;

/* Scheduled input (pins, UART bytes), kept sorted by cycle; equal cycles keep their order of arrival. */
typedef struct {
	uint64_t cycle;
	uint8_t kind; /* 'i' pins, 's' UART bytes */
	char port;
	uint8_t mask, value;
	uint8_t uart;
	uint8_t *bytes;
	uint32_t nbytes;
} sched_t;

static sched_t sched[MAX_SCHEDULED];
static int n_sched;

/* Per-port output level reported last, and the external levels driven on inputs. */
#define N_PORTS 11
static const char port_names[N_PORTS + 1] = "ABCDEFGHJKL";
static int port_last_out[N_PORTS];
static avr_ioport_external_t port_external[N_PORTS];

/* UARTs */
typedef enum { UART_NONE, UART_PIPE, UART_PTY, UART_TCP } uart_mode_t;
typedef struct {
	uart_mode_t mode;
	int tcp_port;
	int listen_fd, fd, pty_slave_fd;
	char path[128];
	uint8_t queue[UART_QUEUE_SIZE]; /* bytes waiting for the emulated receiver */
	uint32_t q_head, q_tail;
	int xoff;
	uint64_t tx_dropped;
	uint16_t ucsrb_addr;
} uart_t;

static uart_t uarts[N_UARTS];
/* ATmega2560 UCSRnB data addresses: receiver enable (RXENn) is bit 4 */
static const uint16_t ucsrb_addrs[N_UARTS] = {0xC1, 0xC9, 0xD1, 0x131};

static uint32_t q_count(const uart_t *u) { return u->q_tail - u->q_head; }

static int q_push(uart_t *u, uint8_t b) {
	if (q_count(u) >= UART_QUEUE_SIZE) return 0;
	u->queue[u->q_tail % UART_QUEUE_SIZE] = b;
	u->q_tail++;
	return 1;
}

/* MPU-6050 responder */
typedef struct {
	int fitted;
	uint8_t regs[128];
	uint8_t selected; /* 8-bit address byte of the open transaction, 0 if none */
	int index;        /* bytes written in this transaction (first one is the register pointer) */
	uint8_t reg;
	avr_irq_t *irq;
} mpu_t;

static mpu_t mpu;

/* simavr 1.6 reports SLA+W ACK/NACK as 0x28/0x30 (data ACK/NACK) when TWDR was written before TWCR, which
 * is how every master sends an address; silicon says 0x18/0x20. Firmware that follows the datasheet's
 * status codes (an ISR switch on TW_STATUS) then takes the wrong branch, so the emulator corrects the status
 * right after simavr has set it (same avr_run call, before the ISR can read it). */
#define TWSR_ADDR 0xB9
static int twi_fix_sla_w;

/* Cycle statistics of watched addresses */
typedef struct {
	uint32_t addr; /* byte address */
	uint64_t last, count, min, max, sum;
	int is_function;
	/* function profiling: the stack pointer at entry and the return address */
	int active;
	uint16_t entry_sp;
	uint32_t ret_addr;
	uint64_t entry_cycle;
} watch_t;

static watch_t watches[MAX_WATCH];

/* Cycle profile: cycles spent at each flash word address while enabled ("H on"), for "where does the time
 * go" questions; dumped by "H" as the addresses with the most cycles. */
#define FLASH_WORDS (256 * 1024 / 2)
static uint32_t *profile_cycles;
static int profiling;
static int n_watch;
static uint64_t next_event_cycle = UINT64_MAX;

/* ----------------------------------------------------------------- I/O hooks */

static void report_port(int idx) {
	avr_ioport_state_t st;
	if (avr_ioctl(avr, AVR_IOCTL_IOPORT_GETSTATE(port_names[idx]), &st) != 0) return;
	int level = st.port & st.ddr;
	if (level != port_last_out[idx]) {
		port_last_out[idx] = level;
		out_printf("p %c %02x %llu\n", port_names[idx], level, (unsigned long long)avr->cycle);
	}
}

static void port_hook(struct avr_irq_t *irq, uint32_t value, void *param) {
	(void)irq;
	(void)value;
	report_port((int)(intptr_t)param);
}

static void uart_out_hook(struct avr_irq_t *irq, uint32_t value, void *param) {
	(void)irq;
	uart_t *u = (uart_t *)param;
	int n = (int)(u - uarts);
	uint8_t b = (uint8_t)value;
	if (u->mode == UART_PIPE) {
		out_printf("u %d %02x %llu\n", n, b, (unsigned long long)avr->cycle);
	} else if (u->fd >= 0) {
		ssize_t w = write(u->fd, &b, 1);
		if (w != 1) u->tx_dropped++; /* nobody reading: a real link loses the byte as well */
	}
}

static void uart_xon_hook(struct avr_irq_t *irq, uint32_t value, void *param) {
	(void)irq;
	(void)value;
	((uart_t *)param)->xoff = 0;
}

static void uart_xoff_hook(struct avr_irq_t *irq, uint32_t value, void *param) {
	(void)irq;
	if (value) ((uart_t *)param)->xoff = 1;
}

static void mpu_set16(int reg, int v) {
	if (v > 32767) v = 32767;
	if (v < -32768) v = -32768;
	mpu.regs[reg] = (uint8_t)(((uint16_t)(int16_t)v) >> 8);
	mpu.regs[reg + 1] = (uint8_t)((uint16_t)(int16_t)v & 0xFF);
}

static void mpu_reset_regs(void) {
	memset(mpu.regs, 0, sizeof(mpu.regs));
	mpu.regs[0x75] = 0x68; /* WHO_AM_I */
	mpu.regs[0x6B] = 0x40; /* PWR_MGMT_1 after power-up: SLEEP set */
	mpu_set16(0x3F, 16384); /* level: 1 g on z at +-2 g full scale */
}

/* The TWI master (the firmware) talks to us through messages: START+ADDR, WRITE data, READ, STOP. */
static void mpu_twi_hook(struct avr_irq_t *irq, uint32_t value, void *param) {
	(void)irq;
	(void)param;
	avr_twi_msg_irq_t v;
	v.u.v = value;
	if (v.u.twi.msg & TWI_COND_STOP) {
		mpu.selected = 0;
		mpu.index = 0;
	}
	if (v.u.twi.msg & TWI_COND_START) {
		if (!(v.u.twi.addr & 1)) twi_fix_sla_w = 1;
		mpu.selected = 0;
		mpu.index = 0;
		if (mpu.fitted && (v.u.twi.addr >> 1) == MPU_ADDRESS) {
			mpu.selected = v.u.twi.addr;
			avr_raise_irq(mpu.irq + TWI_IRQ_INPUT, avr_twi_irq_msg(TWI_COND_ACK, mpu.selected, 1));
			out_printf("t %02x %c %02x %llu\n", MPU_ADDRESS, (v.u.twi.addr & 1) ? 'r' : 'w', mpu.reg,
			           (unsigned long long)avr->cycle);
		}
		/* not fitted or another address: no ACK, the master sees SLA NACK */
	}
	if (!mpu.selected) return;
	if (v.u.twi.msg & TWI_COND_WRITE) {
		avr_raise_irq(mpu.irq + TWI_IRQ_INPUT, avr_twi_irq_msg(TWI_COND_ACK, mpu.selected, 1));
		if (mpu.index == 0) {
			mpu.reg = v.u.twi.data & 0x7F;
		} else {
			/* only the configuration registers are writable; measurements belong to the physics */
			if (mpu.reg < 0x3B || mpu.reg > 0x48) mpu.regs[mpu.reg] = v.u.twi.data;
			if (mpu.reg == 0x6B && (v.u.twi.data & 0x80)) mpu_reset_regs();
			mpu.reg = (mpu.reg + 1) & 0x7F;
		}
		mpu.index++;
	}
	if (v.u.twi.msg & TWI_COND_READ) {
		uint8_t data = mpu.regs[mpu.reg];
		avr_raise_irq(mpu.irq + TWI_IRQ_INPUT, avr_twi_irq_msg(TWI_COND_READ, mpu.selected, data));
		mpu.reg = (mpu.reg + 1) & 0x7F;
		mpu.index++;
	}
}

/* ----------------------------------------------------------------- scheduling */

static uint64_t wake_noop(avr_t *a, avr_cycle_count_t when, void *param) {
	(void)a;
	(void)when;
	(void)param;
	return 0;
}

static uint64_t run_target;

/* A sleeping core jumps to its next cycle timer: keep one (a single one: simavr has only 64 timer slots) at
 * the next scheduled input or the end of the run, whichever comes first, so that input lands on time. */
static void rearm_wake(void) {
	uint64_t w = next_event_cycle < run_target ? next_event_cycle : run_target;
	if (w > avr->cycle && w != UINT64_MAX) avr_cycle_timer_register(avr, w - avr->cycle, wake_noop, NULL);
}

static void update_next_event(void) {
	next_event_cycle = n_sched ? sched[0].cycle : UINT64_MAX;
	rearm_wake();
}

static int schedule(const sched_t *s) {
	if (n_sched >= MAX_SCHEDULED) return 0;
	int pos = n_sched;
	while (pos > 0 && sched[pos - 1].cycle > s->cycle) pos--;
	memmove(&sched[pos + 1], &sched[pos], (size_t)(n_sched - pos) * sizeof(sched_t));
	sched[pos] = *s;
	n_sched++;
	update_next_event();
	return 1;
}

static int port_index(char name) {
	const char *p = strchr(port_names, name);
	return (p && name) ? (int)(p - port_names) : -1;
}

static void apply_pins(char port, uint8_t mask, uint8_t value) {
	int idx = port_index(port);
	avr_ioport_external_t *ext = &port_external[idx];
	ext->name = port;
	ext->mask = (uint8_t)(ext->mask | mask);
	ext->value = (uint8_t)((ext->value & ~mask) | (value & mask));
	/* SET_EXTERNAL keeps the level through later writes to PORTx (pull-up handling); the pin IRQ makes the
	 * change visible in PINx and raises pin-change / external interrupts. */
	avr_ioctl(avr, AVR_IOCTL_IOPORT_SET_EXTERNAL(port), ext);
	for (int bit = 0; bit < 8; bit++) {
		if (!(mask & (1 << bit))) continue;
		avr_irq_t *irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(port), bit);
		avr_raise_irq(irq, (value >> bit) & 1);
	}
}

static void fire_due(void) {
	while (n_sched && sched[0].cycle <= avr->cycle) {
		sched_t s = sched[0];
		memmove(&sched[0], &sched[1], (size_t)(n_sched - 1) * sizeof(sched_t));
		n_sched--;
		if (s.kind == 'i') {
			apply_pins(s.port, s.mask, s.value);
		} else {
			uart_t *u = &uarts[s.uart];
			for (uint32_t k = 0; k < s.nbytes; k++)
				if (!q_push(u, s.bytes[k])) break; /* overrun of our own queue: bytes lost, as on a wire */
			free(s.bytes);
		}
	}
	update_next_event();
}

/* Hand queued bytes to the emulated receiver while it has room; it paces them at its baud rate. */
static void feed_uarts(void) {
	for (int n = 0; n < N_UARTS; n++) {
		uart_t *u = &uarts[n];
		if (u->q_head == u->q_tail) continue;
		if (!(avr->data[u->ucsrb_addr] & (1 << 4))) continue; /* receiver not enabled yet: keep the bytes */
		while (!u->xoff && u->q_head != u->q_tail) {
			uint8_t b = u->queue[u->q_head % UART_QUEUE_SIZE];
			u->q_head++;
			avr_raise_irq(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0' + n), UART_IRQ_INPUT), b);
		}
	}
}

/* pty / tcp: accept a client, read what it sent into the queue */
static void poll_links(void) {
	for (int n = 0; n < N_UARTS; n++) {
		uart_t *u = &uarts[n];
		if (u->mode == UART_TCP && u->fd < 0) {
			int c = accept(u->listen_fd, NULL, NULL);
			if (c >= 0) {
				fcntl(c, F_SETFL, O_NONBLOCK);
				u->fd = c;
			}
		}
		if (u->fd < 0 || (u->mode != UART_PTY && u->mode != UART_TCP)) continue;
		uint8_t buf[256];
		uint32_t room = UART_QUEUE_SIZE - q_count(u);
		if (room == 0) continue;
		ssize_t r = read(u->fd, buf, room < sizeof(buf) ? room : sizeof(buf));
		if (r > 0) {
			for (ssize_t k = 0; k < r; k++) q_push(u, buf[k]);
		} else if (r == 0 && u->mode == UART_TCP) {
			close(u->fd); /* client left: wait for the next one */
			u->fd = -1;
		}
	}
}

static int links_active;

static uint64_t poll_timer(avr_t *a, avr_cycle_count_t when, void *param) {
	(void)a;
	(void)param;
	poll_links();
	return when + POLL_PERIOD_CYCLES;
}

static void arm_timers(void) {
	if (links_active) avr_cycle_timer_register(avr, POLL_PERIOD_CYCLES, poll_timer, NULL);
	rearm_wake();
}

/* ----------------------------------------------------------------- running */

static void check_watches(uint32_t pc_bytes) {
	for (int k = 0; k < n_watch; k++) {
		watch_t *w = &watches[k];
		if (w->is_function) {
			if (w->active && pc_bytes == w->ret_addr && avr->data[0x5D] + (avr->data[0x5E] << 8) == w->entry_sp + 3) {
				uint64_t d = avr->cycle - w->entry_cycle;
				w->count++;
				w->sum += d;
				if (d > w->max) w->max = d;
				if (d < w->min) w->min = d;
				w->active = 0;
			}
			if (!w->active && pc_bytes == w->addr) {
				/* at entry the 3-byte return address (word address, big-endian) sits above SP */
				uint16_t sp = (uint16_t)(avr->data[0x5D] + (avr->data[0x5E] << 8));
				uint32_t ret = ((uint32_t)avr->data[sp + 1] << 16) | ((uint32_t)avr->data[sp + 2] << 8) |
				               avr->data[sp + 3];
				w->active = 1;
				w->entry_sp = sp;
				w->ret_addr = ret * 2;
				w->entry_cycle = avr->cycle;
			}
		} else if (pc_bytes == w->addr) {
			if (w->last) {
				uint64_t d = avr->cycle - w->last;
				w->count++;
				w->sum += d;
				if (d > w->max) w->max = d;
				if (d < w->min) w->min = d;
			}
			w->last = avr->cycle;
		}
	}
}

static void run_until(uint64_t target) {
	run_target = target;
	rearm_wake();
	while (avr->cycle < target) {
		if (avr->cycle >= next_event_cycle) fire_due();
		feed_uarts();
		uint32_t pc_before = avr->pc;
		uint64_t cycle_before = avr->cycle;
		int state = avr_run(avr);
		if (profiling && pc_before / 2 < FLASH_WORDS)
			profile_cycles[pc_before / 2] += (uint32_t)(avr->cycle - cycle_before);
		if (avr->pc == 0 && pc_before != 0) {
			/* reset (watchdog, or a jump to the reset vector): cycle timers were cleared */
			out_printf("R %llu\n", (unsigned long long)avr->cycle);
			/* the reset cleared PORTx/DDRx without a register write: report the outputs going low */
			for (int idx = 0; idx < N_PORTS; idx++)
				if (port_last_out[idx] >= 0) report_port(idx);
			for (int k = 0; k < n_watch; k++) watches[k].active = 0;
			arm_timers();
		}
		if (twi_fix_sla_w) {
			uint8_t st = avr->data[TWSR_ADDR];
			if ((st & 0xF8) == 0x28) avr->data[TWSR_ADDR] = (uint8_t)((st & 0x07) | 0x18);
			if ((st & 0xF8) == 0x30) avr->data[TWSR_ADDR] = (uint8_t)((st & 0x07) | 0x20);
			twi_fix_sla_w = 0;
		}
		if (n_watch) check_watches(avr->pc);
		if (state == cpu_Done || state == cpu_Crashed) {
			if (!stopped_reported) {
				out_printf("x %s %llu\n", state == cpu_Done ? "done" : "crashed", (unsigned long long)avr->cycle);
				stopped_reported = 1;
			}
			/* a stopped core does not advance its clock: account the time so the driver is not stuck */
			avr->cycle = target;
		}
	}
	if (avr->cycle >= next_event_cycle) fire_due();
}

/* ----------------------------------------------------------------- set-up */

static void setup_uart(int n) {
	uart_t *u = &uarts[n];
	u->fd = -1;
	u->listen_fd = -1;
	u->pty_slave_fd = -1;
	u->ucsrb_addr = ucsrb_addrs[n];
	uint32_t flags = 0;
	char name = (char)('0' + n);
	avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS(name), &flags);
	/* on every UART, connected or not: POLL_SLEEP usleep()s on idle status reads (200x slower polled
	 * firmware, and wall-clock dependent), STDIO prints lines */
	flags &= ~(uint32_t)(AVR_UART_FLAG_POLL_SLEEP | AVR_UART_FLAG_STDIO);
	avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS(name), &flags);
	if (u->mode == UART_NONE) return;
	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ(name), UART_IRQ_OUTPUT), uart_out_hook, u);
	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ(name), UART_IRQ_OUT_XON), uart_xon_hook, u);
	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ(name), UART_IRQ_OUT_XOFF), uart_xoff_hook, u);
	if (u->mode == UART_PTY) {
		int master, slave;
		if (openpty(&master, &slave, u->path, NULL, NULL) != 0) die("openpty for UART%d: %s", n, strerror(errno));
		struct termios t;
		tcgetattr(slave, &t);
		cfmakeraw(&t);
		tcsetattr(slave, TCSANOW, &t);
		tcgetattr(master, &t);
		cfmakeraw(&t);
		tcsetattr(master, TCSANOW, &t);
		fcntl(master, F_SETFL, O_NONBLOCK);
		u->fd = master;
		u->pty_slave_fd = slave; /* kept open: the master gets no EIO while no client is attached */
		links_active = 1;
	} else if (u->mode == UART_TCP) {
		int s = socket(AF_INET, SOCK_STREAM, 0);
		int one = 1;
		setsockopt(s, SOL_SOCKET, SO_REUSEADDR, &one, sizeof(one));
		struct sockaddr_in a = {0};
		a.sin_family = AF_INET;
		a.sin_port = htons((uint16_t)u->tcp_port);
		a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
		if (bind(s, (struct sockaddr *)&a, sizeof(a)) != 0)
			die("UART%d: cannot listen on 127.0.0.1:%d: %s", n, u->tcp_port, strerror(errno));
		listen(s, 1);
		socklen_t len = sizeof(a);
		getsockname(s, (struct sockaddr *)&a, &len);
		u->tcp_port = ntohs(a.sin_port);
		fcntl(s, F_SETFL, O_NONBLOCK);
		u->listen_fd = s;
		snprintf(u->path, sizeof(u->path), "127.0.0.1:%d", u->tcp_port);
		links_active = 1;
	} else {
		snprintf(u->path, sizeof(u->path), "pipe");
	}
}

static uart_mode_t parse_uart_mode(const char *s, int *tcp_port) {
	if (!strcmp(s, "pipe")) return UART_PIPE;
	if (!strcmp(s, "pty")) return UART_PTY;
	if (!strcmp(s, "none")) return UART_NONE;
	if (!strncmp(s, "tcp:", 4)) {
		char *end;
		long p = strtol(s + 4, &end, 10);
		if (*end || p < 0 || p > 65535) die("bad TCP port in '%s' (want tcp:0..65535)", s);
		*tcp_port = (int)p;
		return UART_TCP;
	}
	die("bad UART mode '%s' (want pipe, pty, tcp:PORT or none)", s);
	return UART_NONE;
}

/* ----------------------------------------------------------------- commands */

static int hexval(char c) {
	if (c >= '0' && c <= '9') return c - '0';
	if (c >= 'a' && c <= 'f') return c - 'a' + 10;
	if (c >= 'A' && c <= 'F') return c - 'A' + 10;
	return -1;
}

static void handle_line(char *line) {
	char *save = NULL;
	char *cmd = strtok_r(line, " \t\r\n", &save);
	if (!cmd) return;
	char *a1 = strtok_r(NULL, " \t\r\n", &save);
	char *a2 = strtok_r(NULL, " \t\r\n", &save);
	char *a3 = strtok_r(NULL, " \t\r\n", &save);
	char *a4 = strtok_r(NULL, " \t\r\n", &save);
	switch (cmd[0]) {
	case 'r': {
		if (!a1) {
			out_printf("e r needs a cycle\n");
			break;
		}
		uint64_t target = strtoull(a1, NULL, 10);
		run_until(target);
		out_printf("k %llu\n", (unsigned long long)avr->cycle);
		break;
	}
	case 'c':
		out_printf("k %llu\n", (unsigned long long)avr->cycle);
		break;
	case 'i': {
		if (!a4 || port_index(a1[0]) < 0 || a1[1]) {
			out_printf("e i needs PORT(A..L) MASK VALUE CYCLE, got '%s'\n", a1 ? a1 : "");
			break;
		}
		sched_t s = {0};
		s.kind = 'i';
		s.port = a1[0];
		s.mask = (uint8_t)strtoul(a2, NULL, 16);
		s.value = (uint8_t)strtoul(a3, NULL, 16);
		s.cycle = strtoull(a4, NULL, 10);
		if (s.cycle < avr->cycle) s.cycle = avr->cycle;
		if (!schedule(&s)) out_printf("e schedule full (%d entries)\n", MAX_SCHEDULED);
		if (avr->cycle >= next_event_cycle) fire_due();
		break;
	}
	case 's': {
		int n = a1 ? atoi(a1) : -1;
		if (!a3 || n < 0 || n >= N_UARTS || uarts[n].mode != UART_PIPE) {
			out_printf("e s needs UART(pipe mode) HEXBYTES CYCLE\n");
			break;
		}
		size_t len = strlen(a2);
		if (len % 2) {
			out_printf("e s: odd number of hex digits\n");
			break;
		}
		sched_t s = {0};
		s.kind = 's';
		s.uart = (uint8_t)n;
		s.nbytes = (uint32_t)(len / 2);
		s.bytes = malloc(s.nbytes ? s.nbytes : 1);
		for (size_t k = 0; k < s.nbytes; k++) {
			int hi = hexval(a2[2 * k]), lo = hexval(a2[2 * k + 1]);
			if (hi < 0 || lo < 0) {
				out_printf("e s: bad hex digit\n");
				free(s.bytes);
				return;
			}
			s.bytes[k] = (uint8_t)(hi * 16 + lo);
		}
		s.cycle = strtoull(a3, NULL, 10);
		if (s.cycle < avr->cycle) s.cycle = avr->cycle;
		if (!schedule(&s)) {
			free(s.bytes);
			out_printf("e schedule full (%d entries)\n", MAX_SCHEDULED);
		}
		if (avr->cycle >= next_event_cycle) fire_due();
		break;
	}
	case 'm': {
		if (a1 && !strcmp(a1, "on")) {
			mpu.fitted = 1;
			break;
		}
		if (a1 && !strcmp(a1, "off")) {
			mpu.fitted = 0;
			break;
		}
		char *rest = strtok_r(NULL, " \t\r\n", &save);
		char *a6 = strtok_r(NULL, " \t\r\n", &save);
		char *a7 = strtok_r(NULL, " \t\r\n", &save);
		if (!a7) {
			out_printf("e m needs AX AY AZ T GX GY GZ or on/off\n");
			break;
		}
		mpu_set16(0x3B, atoi(a1));
		mpu_set16(0x3D, atoi(a2));
		mpu_set16(0x3F, atoi(a3));
		mpu_set16(0x41, atoi(a4));
		mpu_set16(0x43, atoi(rest));
		mpu_set16(0x45, atoi(a6));
		mpu_set16(0x47, atoi(a7));
		break;
	}
	case 'w':
	case 'f': {
		if (!a1 || n_watch >= MAX_WATCH) {
			out_printf("e %c needs a hex address (at most %d watches)\n", cmd[0], MAX_WATCH);
			break;
		}
		watch_t *w = &watches[n_watch++];
		memset(w, 0, sizeof(*w));
		w->addr = (uint32_t)strtoul(a1, NULL, 16);
		w->min = UINT64_MAX;
		w->is_function = cmd[0] == 'f';
		break;
	}
	case 'S':
		for (int k = 0; k < n_watch; k++) {
			watch_t *w = &watches[k];
			out_printf("%cs %x %llu %llu %llu %llu\n", w->is_function ? 'f' : 'w', w->addr,
			           (unsigned long long)w->count, (unsigned long long)(w->count ? w->min : 0),
			           (unsigned long long)w->max, (unsigned long long)w->sum);
		}
		out_printf("k %llu\n", (unsigned long long)avr->cycle);
		break;
	case 'M': {
		/* raw SRAM / register file bytes, no side effects */
		uint32_t addr = a1 ? (uint32_t)strtoul(a1, NULL, 16) : 0, len = a2 ? (uint32_t)strtoul(a2, NULL, 10) : 0;
		if (!a2 || len == 0 || len > 4096 || addr + len > (uint32_t)avr->ramend + 1) {
			out_printf("e M needs ADDR(hex) LEN(1..4096) inside the data space\n");
			break;
		}
		out_printf("mem ");
		for (uint32_t k = 0; k < len; k++) out_printf("%02x", avr->data[addr + k]);
		out_printf("\n");
		break;
	}
	case 'I': {
		/* one I/O register read as the CPU would read it (timer counters are computed on read); only for
		 * registers whose read has no side effect (not UDRn, TWDR) */
		uint32_t addr = a1 ? (uint32_t)strtoul(a1, NULL, 16) : 0;
		if (!a1 || addr < 0x20 || addr >= 0x20 + MAX_IOs) {
			out_printf("e I needs an I/O register address 0x20..0x%x\n", 0x20 + MAX_IOs - 1);
			break;
		}
		avr_io_addr_t io = AVR_DATA_TO_IO(addr);
		uint8_t v = avr->io[io].r.c ? avr->io[io].r.c(avr, (avr_io_addr_t)addr, avr->io[io].r.param) : avr->data[addr];
		out_printf("mem %02x\n", v);
		break;
	}
	case 'H': {
		if (a1 && (!strcmp(a1, "on") || !strcmp(a1, "off"))) {
			if (!profile_cycles) profile_cycles = calloc(FLASH_WORDS, sizeof(uint32_t));
			if (!profile_cycles) die("out of memory for the cycle profile");
			profiling = !strcmp(a1, "on");
			break;
		}
		/* the N (default 40) addresses with the most cycles: "h BYTE_ADDR CYCLES" */
		int n = a1 ? atoi(a1) : 40;
		if (!profile_cycles || n <= 0) {
			out_printf("k %llu\n", (unsigned long long)avr->cycle);
			break;
		}
		static uint8_t taken[FLASH_WORDS];
		memset(taken, 0, sizeof(taken));
		for (int k = 0; k < n; k++) {
			uint32_t best = 0, at = 0;
			for (uint32_t w = 0; w < FLASH_WORDS; w++)
				if (!taken[w] && profile_cycles[w] > best) best = profile_cycles[w], at = w;
			if (!best) break;
			taken[at] = 1;
			out_printf("h %x %u\n", at * 2, best);
		}
		out_printf("k %llu\n", (unsigned long long)avr->cycle);
		break;
	}
	case 'q':
		out_flush();
		exit(0);
	default:
		out_printf("e unknown command '%s'\n", cmd);
	}
}

static void usage(void) {
	fprintf(stderr,
	        "usage: emass_emu --elf FILE [--mcu atmega2560] [--freq 16000000]\n"
	        "                 [--uart0 pipe|pty|tcp:PORT|none] [--uart1 ...] [--imu on|off]\n"
	        "                 [--control stdio|unix:PATH]\n");
	exit(2);
}

int main(int argc, char **argv) {
	const char *elf = NULL, *mcu = "atmega2560", *control = "stdio";
	uint32_t freq = 16000000;
	int imu = 1;
	uarts[0].mode = UART_PIPE;
	uarts[1].mode = UART_NONE;
	uarts[2].mode = UART_NONE;
	uarts[3].mode = UART_NONE;
	static struct option opts[] = {{"elf", 1, 0, 'e'},   {"mcu", 1, 0, 'm'},   {"freq", 1, 0, 'f'},
	                               {"uart0", 1, 0, '0'}, {"uart1", 1, 0, '1'}, {"imu", 1, 0, 'i'},
	                               {"control", 1, 0, 'c'}, {"help", 0, 0, 'h'}, {0, 0, 0, 0}};
	int o;
	while ((o = getopt_long(argc, argv, "", opts, NULL)) != -1) {
		switch (o) {
		case 'e': elf = optarg; break;
		case 'm': mcu = optarg; break;
		case 'f': freq = (uint32_t)strtoul(optarg, NULL, 10); break;
		case '0': uarts[0].mode = parse_uart_mode(optarg, &uarts[0].tcp_port); break;
		case '1': uarts[1].mode = parse_uart_mode(optarg, &uarts[1].tcp_port); break;
		case 'i':
			if (strcmp(optarg, "on") && strcmp(optarg, "off")) die("--imu takes on or off, not '%s'", optarg);
			imu = !strcmp(optarg, "on");
			break;
		case 'c': control = optarg; break;
		default: usage();
		}
	}
	if (!elf) usage();
	signal(SIGPIPE, SIG_IGN);
	/* the control channel keeps the original stdout; simavr's own messages (it printf()s some, e.g. when
	 * loading) go to stderr so they can never interleave with the protocol */
	ctl_out_fd = dup(1);
	if (ctl_out_fd < 0 || dup2(2, 1) < 0) die("cannot set up the control channel: %s", strerror(errno));

	elf_firmware_t fw;
	memset(&fw, 0, sizeof(fw));
	FILE *probe = fopen(elf, "rb");
	if (!probe) die("cannot read firmware '%s': %s", elf, strerror(errno));
	uint8_t ident[20] = {0};
	size_t got = fread(ident, 1, sizeof(ident), probe);
	fclose(probe);
	/* simavr's loader accepts any file: check the ELF magic and e_machine == EM_AVR (83) first */
	if (got < sizeof(ident) || memcmp(ident, "\x7f" "ELF", 4) != 0 || ident[18] != 83 || ident[19] != 0)
		die("'%s' is not a readable AVR ELF file", elf);
	if (elf_read_firmware(elf, &fw) != 0 || fw.flashsize == 0) die("'%s' is not a readable AVR ELF file", elf);
	/* Arduino ELFs carry no .mmcu section: the board is given on the command line */
	snprintf(fw.mmcu, sizeof(fw.mmcu), "%s", mcu);
	fw.frequency = freq;
	avr = avr_make_mcu_by_name(fw.mmcu);
	if (!avr) die("simavr knows no MCU '%s'", mcu);
	avr_init(avr);
	avr->log = 0;
	avr_load_firmware(avr, &fw);
	avr->frequency = freq;

	/* external interrupt pins held at a level made simavr 1.6 poll every cycle: edge semantics suffice */
	for (int n = 0; n < 8; n++) avr_extint_set_strict_lvl_trig(avr, (uint8_t)n, 0);

	for (int idx = 0; idx < N_PORTS; idx++) {
		port_last_out[idx] = 0;
		avr_irq_t *reg_port = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(port_names[idx]), IOPORT_IRQ_REG_PORT);
		avr_irq_t *ddr = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(port_names[idx]), IOPORT_IRQ_DIRECTION_ALL);
		if (!reg_port) {
			port_last_out[idx] = -1;
			continue;
		}
		avr_irq_register_notify(reg_port, port_hook, (void *)(intptr_t)idx);
		avr_irq_register_notify(ddr, port_hook, (void *)(intptr_t)idx);
	}
	for (int n = 0; n < N_UARTS; n++) setup_uart(n);

	static const char *mpu_names[2] = {[TWI_IRQ_INPUT] = "8>mpu6050.out", [TWI_IRQ_OUTPUT] = "32<mpu6050.in"};
	mpu.irq = avr_alloc_irq(&avr->irq_pool, 0, 2, mpu_names);
	avr_irq_register_notify(mpu.irq + TWI_IRQ_OUTPUT, mpu_twi_hook, NULL);
	avr_connect_irq(mpu.irq + TWI_IRQ_INPUT, avr_io_getirq(avr, AVR_IOCTL_TWI_GETIRQ(0), TWI_IRQ_INPUT));
	avr_connect_irq(avr_io_getirq(avr, AVR_IOCTL_TWI_GETIRQ(0), TWI_IRQ_OUTPUT), mpu.irq + TWI_IRQ_OUTPUT);
	mpu_reset_regs();
	mpu.fitted = imu;

	if (!strncmp(control, "unix:", 5)) {
		int s = socket(AF_UNIX, SOCK_STREAM, 0);
		struct sockaddr_un a = {0};
		a.sun_family = AF_UNIX;
		snprintf(a.sun_path, sizeof(a.sun_path), "%s", control + 5);
		unlink(a.sun_path);
		if (bind(s, (struct sockaddr *)&a, sizeof(a)) != 0 || listen(s, 1) != 0)
			die("cannot listen on unix socket '%s': %s", a.sun_path, strerror(errno));
		fprintf(stderr, "emass_emu: waiting for the driver on %s\n", a.sun_path);
		int c = accept(s, NULL, NULL);
		if (c < 0) die("accept on '%s': %s", a.sun_path, strerror(errno));
		ctl_in = fdopen(c, "r");
		ctl_out_fd = c;
	} else if (!strcmp(control, "stdio")) {
		ctl_in = stdin;
	} else {
		die("bad --control '%s' (want stdio or unix:PATH)", control);
	}

	arm_timers();
	out_printf("hello emass_emu %d mcu=%s freq=%u", EMU_PROTOCOL_VERSION, mcu, freq);
	for (int n = 0; n < 2; n++)
		out_printf(" uart%d=%s", n, uarts[n].mode == UART_NONE ? "none" : uarts[n].path);
	out_printf(" imu=%s\n", mpu.fitted ? "on" : "off");
	out_printf("k %llu\n", (unsigned long long)avr->cycle);
	out_flush();

	char *line = NULL;
	size_t cap = 0;
	while (getline(&line, &cap, ctl_in) > 0) {
		handle_line(line);
		out_flush();
	}
	return 0;
}
